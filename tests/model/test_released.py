"""`xvo import`: the authors' released checkpoints (built here from the name/shape fixtures in
tests/data/released/, in the released file layout) -> xvo checkpoints that run everywhere;
the restricted unpickler refuses a malicious file without running it."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from xvo.cli import main
from xvo.errors import InputError
from xvo.model import build_model, load_model
from xvo.model.released import (
    import_maskflownet,
    import_xvo_checkpoint,
    left_out_reason,
    released_config,
    released_name_map,
)
from xvo.model.safeload import Opaque, UnsafeCheckpointError, load_checkpoint

from .released_fixture import NARROW as NARROW_CHANNELS
from .released_fixture import random_state, read_shapes, write_training_checkpoint

NARROW = ["input_size=[192,256]", *NARROW_CHANNELS]


@pytest.fixture(scope="module")
def teacher_state():
    return random_state(read_shapes("teacher_state.tsv"))


@pytest.fixture(scope="module")
def released_file(tmp_path_factory, teacher_state):
    return write_training_checkpoint(tmp_path_factory.mktemp("released") / "xvo_kitti_sl.pt", teacher_state)


@pytest.fixture(scope="module")
def imported(tmp_path_factory, released_file):
    out = tmp_path_factory.mktemp("imported") / "xvo_kitti_sl.safetensors"
    return import_xvo_checkpoint(released_file, out)


def test_every_released_tensor_has_a_name_or_a_reason():
    shapes = read_shapes("teacher_state.tsv") | read_shapes("student_extra_state.tsv")
    names = released_name_map()
    unaccounted = [k for k in shapes if k not in names and left_out_reason(k) is None]
    assert not unaccounted
    assert set(names) <= set(shapes)  # the map names nothing the released files lack
    own = build_model(released_config()).state_dict()
    assert set(names.values()) == set(own) - {"head.pose_mean", "head.pose_std"}
    bad = [k for k, v in names.items() if tuple(own[v].shape) != shapes[k]]
    assert not bad
    left = sum(int(np.prod(s)) for k, s in read_shapes("teacher_state.tsv").items() if k not in names)
    assert left == 2_226_800  # stage 2's never-run 1/4 estimator and context network


def test_import_keeps_every_tensor_and_the_training_state_stays_inert(imported, released_file, teacher_state):
    weights, report = imported
    assert report.tensors == 305 and report.epoch == 14
    assert len(report.left_out) == 1 and sum(len(v) for v in report.left_out.values()) == 26
    model = load_model(weights)
    assert model.config.name == "released" and model.config.encoder.variant == "maskflownet"
    ours = model.state_dict()
    for src, dst in released_name_map().items():
        torch.testing.assert_close(ours[dst], teacher_state[src], rtol=0, atol=0)
    raw = load_checkpoint(released_file)
    assert isinstance(raw["scheduler"], Opaque) and raw["scheduler"].qualname == "torch.optim.lr_scheduler.StepLR"
    assert set(raw["optimizer_state_dict"]) == {"state", "param_groups"}


def test_student_checkpoint_imports_without_its_training_decoders(tmp_path, teacher_state):
    # the decoders' big tensors (the 180 M-parameter adapter, 512-channel deconvs) are expanded scalars
    state = teacher_state | random_state(read_shapes("student_extra_state.tsv"), seed=1, huge=100_000)
    path = write_training_checkpoint(tmp_path / "xvo_nusc_ytb_ssl.pt", state)
    assert path.stat().st_size < 200e6
    weights, report = import_xvo_checkpoint(path, tmp_path / "student.safetensors")
    text = report.summary()
    assert "left out 1 tensors" not in text and "audio decoder" in text and "auxiliary decoder" in text
    assert report.left_out_parameters > 180e6
    assert load_model(weights).config.aux == []


def test_a_misshaped_or_missing_tensor_is_an_error_naming_it(tmp_path, teacher_state):
    state = dict(teacher_state)
    state["decoder.rot.weight"] = torch.zeros(9, 64)
    del state["transformer.blocks.2.attn.qkv.bias"]
    path = write_training_checkpoint(tmp_path / "bad.pt", state)
    with pytest.raises(InputError) as e:
        import_xvo_checkpoint(path, tmp_path / "bad.safetensors")
    msg = str(e.value)
    assert "decoder.rot.weight (9, 64)" in msg and "(9, 128)" in msg
    assert "missing: transformer.blocks.2.attn.qkv.bias" in msg
    assert not (tmp_path / "bad.safetensors").exists()


def test_an_unknown_tensor_is_an_error(tmp_path, teacher_state):
    path = write_training_checkpoint(tmp_path / "extra.pt", teacher_state | {"decoder.fc4.weight": torch.zeros(3, 3)})
    with pytest.raises(InputError, match="1 tensors unknown: decoder.fc4.weight"):
        import_xvo_checkpoint(path, tmp_path / "extra.safetensors")


class _Payload:
    """Unpickling this calls os.system: what a malicious checkpoint does."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _EvalPayload:
    def __reduce__(self):
        return (eval, ("__import__('os').getpid()",))


@pytest.mark.parametrize("payload", ["system", "eval"])
def test_a_malicious_pickle_is_refused_and_nothing_runs(tmp_path, teacher_state, payload, capsys):
    marker = tmp_path / "pwned"
    evil = _Payload(marker) if payload == "system" else _EvalPayload()
    path = tmp_path / "evil.pt"
    torch.save({"epoch": 1, "model_state_dict": {"decoder.fc3.bias": teacher_state["decoder.fc3.bias"]},
                "scheduler": evil}, path)
    with pytest.raises(UnsafeCheckpointError, match="refused") as e:
        load_checkpoint(path)
    assert ("system" in str(e.value)) if payload == "system" else ("eval" in str(e.value))
    assert not marker.exists()
    assert main(["import", "xvo-official", str(path), "--out", str(tmp_path / "m.safetensors")]) == 2
    assert "refused" in capsys.readouterr().err and not marker.exists()
    assert main(["import", "maskflownet", str(path), "--out", str(tmp_path / "e.safetensors")]) == 2
    assert not marker.exists()


class _ScriptedSetstate(torch.nn.Module):
    """A TorchScript module whose scripted ``__setstate__`` runs when the archive is loaded."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x

    @torch.jit.export
    def __getstate__(self) -> tuple[bool, bool]:
        return (self.training, self.training)

    @torch.jit.export
    def __setstate__(self, state: tuple[bool, bool]) -> None:
        print("TORCHSCRIPT-SETSTATE-RAN")
        self.training = state[0]


@pytest.mark.parametrize("command", ["xvo-official", "maskflownet"])
def test_a_torchscript_archive_is_refused_before_its_code_runs(tmp_path, command, capfd):
    path = tmp_path / "evil.pt"
    torch.jit.save(torch.jit.script(_ScriptedSetstate()), str(path))
    capfd.readouterr()
    with pytest.raises(UnsafeCheckpointError, match="TorchScript archive"):
        load_checkpoint(path)
    assert main(["import", command, str(path), "--out", str(tmp_path / "m.safetensors")]) == 2
    out, err = capfd.readouterr()
    assert "TORCHSCRIPT-SETSTATE-RAN" not in out + err
    assert err.count("\n") == 1 and "evil.pt" in err and "refused" in err
    assert not (tmp_path / "m.safetensors").exists()


def test_a_zip_with_foreign_members_or_a_damaged_zip_is_one_line(tmp_path):
    import zipfile

    odd = tmp_path / "odd.pt"
    with zipfile.ZipFile(odd, "w") as z:
        z.writestr("a/data.pkl", b"")
        z.writestr("a/payload.so", b"")
    with pytest.raises(UnsafeCheckpointError, match="payload.so"):
        load_checkpoint(odd)
    plain = tmp_path / "plain.pt"
    torch.save({"w": torch.zeros(2)}, plain)
    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes(plain.read_bytes()[:-30])
    with pytest.raises(InputError, match="damaged.pt"):
        load_checkpoint(damaged)


@pytest.mark.parametrize("command", ["xvo-official", "maskflownet"])
def test_truncated_zip_checkpoint_names_the_file(tmp_path, command, capsys):
    """The bug: a checkpoint cut in half said only "Invalid argument" (the zip reader's errno)."""
    plain = tmp_path / "plain.pt"
    torch.save({"w": torch.zeros(10_000)}, plain)
    half = tmp_path / "half.pt"
    half.write_bytes(plain.read_bytes()[: plain.stat().st_size // 2])
    assert main(["import", command, str(half), "--out", str(tmp_path / "m.safetensors")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "half.pt: not a readable PyTorch checkpoint: a truncated zip" in err, err


def test_maskflownet_weights_start_a_released_teacher(tmp_path, teacher_state):
    from xvo.train.pretrain import load_encoder

    prefix = "encoder.maskflownet."
    mfn = {k[len(prefix):]: v for k, v in teacher_state.items() if k.startswith(prefix)}
    mfn["num_updates"] = torch.tensor(300000)  # a tensor the released code skips as well
    torch.save(mfn, tmp_path / "8caNov12-1532_300000.pth")
    out, report = import_maskflownet(tmp_path / "8caNov12-1532_300000.pth", tmp_path / "mfn.safetensors")
    assert report.skipped_unknown == ["encoder.maskflownet.num_updates"]
    model = build_model(released_config())
    load_encoder(model, out)
    for src, dst in released_name_map().items():
        if src.startswith(prefix):
            torch.testing.assert_close(model.state_dict()[dst], teacher_state[src], rtol=0, atol=0)
    with pytest.raises(InputError, match="do not fit"):  # not for this project's own encoder
        from xvo.model import model_config

        load_encoder(build_model(model_config("paper")), out)


def test_import_cli_then_run_and_label_use_the_imported_model(imported, released_file, tmp_path, capsys):
    from xvo.layout import SequencePaths, frame_name, write_image, write_times

    out = tmp_path / "w" / "m.safetensors"
    assert main(["import", "xvo-official", str(released_file), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "imported 305 tensors" in text and "left out 26 tensors" in text
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (60, 110, 3), dtype=np.uint8)
    sp = SequencePaths(tmp_path / "pool", "00")
    for i in range(3):
        write_image(sp.image_dir / frame_name(i), np.ascontiguousarray(base[:, 5 * i: 5 * i + 90]))
    write_times(sp.times, np.arange(3) / 10)
    assert main(["run", str(sp.image_dir), "--model", str(out), "--out", str(tmp_path / "run"), "--quiet",
                 "--no-plot", "--device", "cpu"]) == 0
    from xvo.trajectory import read_kitti

    poses = read_kitti(tmp_path / "run" / "image_2.txt")
    steps = np.linalg.inv(poses[:-1]) @ poses[1:]
    assert np.isfinite(steps).all() and np.abs(steps[0] - steps[1]).max() > 1e-5  # another pair, another pose
    assert main(["label", "--model", str(out), "--data", str(tmp_path / "pool"), "--device", "cpu", "--quiet",
                 "--keep", "1.0"]) == 0


def test_the_released_network_exports_to_onnx(tmp_path):
    # The imported checkpoints are this preset. Narrow channels and a 3x3 correlation window keep
    # the same graph (tracing the full one takes ~30 s: the correlation's 81 shifts per level).
    pytest.importorskip("onnxruntime")
    from xvo.model import build_model, model_config
    from xvo.model.export import check_onnx, export_onnx

    torch.manual_seed(0)
    model = build_model(model_config("released", overrides=NARROW)).eval()
    # the bare network: the graph's resize (tested in test_export_cli) would blur the comparison
    path = export_onnx(model, tmp_path / "released.onnx", preprocess=False)
    assert check_onnx(model, path, batch=1) < 1e-5


def test_import_bad_inputs_are_one_line_errors(tmp_path, capsys):
    assert main(["import", "xvo-official", str(tmp_path / "none.pt"), "--out", str(tmp_path / "m.safetensors")]) == 2
    assert "not found" in capsys.readouterr().err
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert main(["import", "xvo-official", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "m.safetensors")]) == 2
    assert "not a readable PyTorch checkpoint" in capsys.readouterr().err
    assert main(["import", "xvo-official", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "m.onnx")]) == 2
    assert ".safetensors" in capsys.readouterr().err


def test_released_trajectories_take_the_rotation_from_the_fisher_mode():
    # the released test code integrates U V^T of A, not the regressed Euler angles
    from xvo import fisher as mf
    from xvo.geometry import euler_to_rotation
    from xvo.model import build_model, model_config

    torch.manual_seed(0)
    model = build_model(model_config("released", overrides=NARROW)).eval()
    with torch.no_grad():
        model.head.fisher.weight.mul_(300.0)  # a concentrated A, so its mode is well defined
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 40, 60, 3), dtype=np.uint8)
    pred = model.predict_pairs(frames[:2], frames[1:])
    want = mf.mode(torch.from_numpy(pred.fisher)).numpy()
    np.testing.assert_allclose(pred.pose[:, :3, :3], want, atol=1e-9)
    np.testing.assert_allclose(euler_to_rotation(pred.euler, degrees=True), want, atol=1e-9)
    with torch.no_grad():
        raw = model(model.prepare(frames[:2], frames[1:]))
    assert np.abs(pred.euler - raw.euler.double().numpy()).max() > 1e-3  # not the regressed angles
