import json

import numpy as np
import pytest
import torch

from xvo.cli import main


@pytest.mark.slow
def test_export_cli_and_onnx_parity(tmp_path, small_teacher, capsys):
    ort = pytest.importorskip("onnxruntime")
    ck = small_teacher.save(tmp_path / "teacher.safetensors")
    out = tmp_path / "teacher.onnx"
    assert main(["export", "--model", str(ck), "--out", str(out)]) == 0
    assert "max abs difference" in capsys.readouterr().out
    # dynamic batch, independent check against PyTorch to 1e-4
    x = torch.rand(3, 6, 96, 160, generator=torch.Generator().manual_seed(7))
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    t, e, A = sess.run(["translation", "euler", "fisher"], {"pair": x.numpy()})
    with torch.no_grad():
        ref = small_teacher(x)
    np.testing.assert_allclose(t, ref.translation.numpy(), atol=1e-4)
    np.testing.assert_allclose(e, ref.euler.numpy(), atol=1e-4)
    np.testing.assert_allclose(A, ref.fisher.numpy(), atol=1e-4)
    assert A.shape == (3, 3, 3)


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
