import json

import numpy as np
import pytest
import torch

from xvo.cli import main


@pytest.mark.slow
def test_export_cli_and_onnx_parity(tmp_path, small_teacher, capsys):
    """The default graph: uint8 frames of any size in, preprocessing inside, pose, A and entropy out."""
    ort = pytest.importorskip("onnxruntime")
    from xvo import fisher as mf
    from xvo.geometry import euler_to_rotation
    from xvo.model.export import read_metadata

    ck = small_teacher.save(tmp_path / "teacher.safetensors")
    out = tmp_path / "teacher.onnx"
    assert main(["export", "--model", str(ck), "--out", str(out)]) == 0
    assert "max abs difference" in capsys.readouterr().out
    meta = read_metadata(out)
    assert meta["input_size"] == "96x160" and meta["xvo_version"]
    assert json.loads(meta["config"])["name"] == "small" and "entropy" in meta["outputs"]
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(7)
    # at the input size the graph's preprocessing is XVO.prepare's: outputs equal predict_pairs
    a, b = (rng.integers(0, 256, (3, 96, 160, 3), dtype=np.uint8) for _ in range(2))
    t, e, pose, A, H = sess.run(["translation", "euler", "pose", "fisher", "entropy"], {"image1": a, "image2": b})
    ref = small_teacher.predict_pairs(a, b)
    np.testing.assert_allclose(t, ref.translation, atol=1e-4)
    np.testing.assert_allclose(e, ref.euler, atol=1e-4)
    np.testing.assert_allclose(A, ref.fisher, atol=1e-4)
    np.testing.assert_allclose(pose, ref.pose, atol=1e-4)
    assert H.dtype == np.float64 and H.shape == (3,) and np.ptp(H) > 0
    np.testing.assert_allclose(H, mf.entropy(torch.from_numpy(A).double()).numpy(), atol=1e-9)
    # another frame size (resized in the graph), dynamic batch
    big = rng.integers(0, 256, (2, 130, 250, 3), dtype=np.uint8)
    e2, pose2, A2, H2 = sess.run(["euler", "pose", "fisher", "entropy"], {"image1": big, "image2": big[::-1].copy()})
    assert pose2.shape == (2, 4, 4) and A2.shape == (2, 3, 3)
    np.testing.assert_allclose(pose2[:, :3, :3], euler_to_rotation(e2.astype(np.float64), degrees=True), atol=1e-5)
    np.testing.assert_allclose(H2, mf.entropy(torch.from_numpy(A2).double()).numpy(), atol=1e-9)


def test_the_demo_plain_cnn_exports_and_matches_pytorch(tmp_path, capsys):
    """The model `xvo demo` trains by default: its pooling once failed inside the ONNX exporter."""
    ort = pytest.importorskip("onnxruntime")
    from xvo.model import build_model, model_config

    torch.manual_seed(0)
    net = build_model(model_config("plain-cnn", overrides=["cnn.channels=[8,8,8,8]"])).eval()
    ck = net.save(tmp_path / "cnn.safetensors")
    out = tmp_path / "cnn.onnx"
    assert main(["export", "--model", str(ck), "--out", str(out)]) == 0
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(3)
    a, b = (rng.integers(0, 256, (2, 96, 160, 3), dtype=np.uint8) for _ in range(2))
    (t,) = sess.run(["translation"], {"image1": a, "image2": b})
    np.testing.assert_allclose(t, net.predict_pairs(a, b).translation, atol=1e-4)


def test_export_missing_checkpoint_exits_2(tmp_path, capsys):
    assert main(["export", "--model", str(tmp_path / "none.safetensors"), "--out", str(tmp_path / "m.onnx")]) == 2
    err = capsys.readouterr().err
    assert "none.safetensors" in err and "Traceback" not in err
    assert not (tmp_path / "m.onnx").exists()


def test_model_summary_json(capsys):
    assert main(["model", "summary", "--config", "small", "--aux", "audio,seg", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["aux"] == ["audio", "seg"]
    assert set(s["parameters"]) >= {"encoder", "transformer", "head", "teacher", "decoder.audio", "decoder.seg", "total"}
    shapes = dict((k, v) for k, v in s["shapes"])
    assert shapes["encoder (output)"] == [1, 218, 24, 40] and shapes["transformer (tokens)"] == [1, 80, 64]


def test_model_summary_table_and_errors(capsys):
    assert main(["model", "summary", "--config", "small", "--set", "transformer.depth=2"]) == 0
    assert "transformer (tokens)" in capsys.readouterr().out
    assert main(["model", "summary", "--config", "small", "--aux", "smell"]) == 2
    assert "unknown task" in capsys.readouterr().err
