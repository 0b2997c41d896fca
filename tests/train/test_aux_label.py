"""Auxiliary pseudo-labels (``xvo label --aux``): DIS flow end to end, resuming after kill -9,
the records that keep labellers apart, the weights lookup, and a student step on the labels."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from xvo.cli import main
from xvo.data.dataset import SequenceDataset
from xvo.errors import InputError, MissingFileError
from xvo.layout import read_flow, read_sequence
from xvo.train.label.dense import label_aux, resize_depth, resize_flow, resize_mask
from xvo.train.label.labellers import DISFlow, make_labeller

from .conftest import TINY_MODEL

SRC = Path(__file__).resolve().parents[2] / "src"


def _unlabelled(tiny_dataset: Path, root: Path, seqs=("00", "01")) -> Path:
    """Frames, times and meta of ``seqs`` only: video as `xvo ingest` leaves it."""
    for s in seqs:
        d = root / "sequences" / s
        d.mkdir(parents=True)
        shutil.copytree(tiny_dataset / "sequences" / s / "image_2", d / "image_2")
        for f in ("times.txt", "meta.json"):
            shutil.copy(tiny_dataset / "sequences" / s / f, d / f)
    return root


@pytest.fixture()
def pool(tiny_dataset, tmp_path):
    return _unlabelled(tiny_dataset, tmp_path / "pool")


def _epe(a, b, valid):
    return float(np.linalg.norm(a - b, axis=-1)[valid].mean())


def test_dis_flow_at_the_label_size_is_close_to_the_exact_flow(tiny_dataset, pool):
    size = (12, 20)
    s = label_aux(pool, {"flow": DISFlow()}, label_size=size, progress=False)
    assert s.written == {"flow": 14} and s.reused == {"flow": 0} and not s.foreign
    info = read_sequence(pool, "00")
    assert info.has_flow and not (info.paths.dir / ".aux-tmp").exists()
    errs, zeros = [], []
    for k in range(7):
        f, v = read_flow(info.paths.flow_dir / f"{k:06d}.png")
        assert f.shape == size + (2,) and v.mean() > 0.6
        gt, gv = read_flow(tiny_dataset / "sequences" / "00" / "flow" / f"{k:06d}.png")
        gt, gv = resize_flow(gt, gv, size)
        ok = v & gv
        errs.append(_epe(f, gt, ok))
        zeros.append(_epe(np.zeros_like(gt), gt, ok))
    assert np.mean(errs) < 0.75 * np.mean(zeros), (errs, zeros)  # DIS follows the exact flow (0.62 measured)
    meta = json.loads(info.paths.meta.read_text())
    assert meta["aux_labels"]["flow"] == {"labeller": "dis", "weights": None, "weights_sha256": None, "preset": "medium",
                                          "label_size": [12, 20], "files": 7, "complete": True}
    assert meta["producer"] == "xvo synth"  # the producer's record is kept
    pool_record = json.loads((pool / "pseudo" / "aux.json").read_text())
    assert pool_record["flow"]["sequences"] == ["00", "01"]
    again = label_aux(pool, {"flow": DISFlow()}, label_size=size, progress=False)
    assert again.written == {} and again.reused == {"flow": 14}


def test_another_label_size_and_foreign_labels(tiny_dataset, pool, tmp_path):
    label_aux(pool, {"flow": DISFlow()}, seqs=["00"], label_size=(12, 20), progress=False)
    with pytest.raises(InputError, match=r"flow/ holds labels of dis .*size \[12, 20\]\); remove that folder"):
        label_aux(pool, {"flow": DISFlow()}, seqs=["00"], label_size=(24, 40), progress=False)
    exact = tmp_path / "exact"
    shutil.copytree(tiny_dataset, exact)
    before = (exact / "sequences" / "00" / "flow" / "000000.png").read_bytes()
    s = label_aux(exact, {"flow": DISFlow()}, seqs=["00"], label_size=(12, 20), progress=False)
    assert s.foreign == [("00", "flow")] and s.written == {}
    assert (exact / "sequences" / "00" / "flow" / "000000.png").read_bytes() == before  # exact labels kept


_SLOW_LABELLER = """
import sys, time
sys.path.insert(0, {src!r})
from xvo.train.label.dense import label_aux
from xvo.train.label.labellers import DISFlow

class Slow(DISFlow):
    def flow(self, a, b):
        out = super().flow(a, b)
        print("batch", flush=True)
        time.sleep(0.4)
        return out

label_aux({root!r}, {{"flow": Slow()}}, seqs=["00"], label_size=(12, 20), batch_size=2, progress=False)
"""


def test_kill_9_then_rerun_redoes_nothing(pool, tmp_path):
    script = tmp_path / "slow.py"
    script.write_text(_SLOW_LABELLER.format(src=str(SRC), root=str(pool)))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    seen = 0
    while seen < 2:  # the second batch is computed: the first one's files are written
        line = proc.stdout.readline()
        assert line, "the labelling script ended early"
        seen += line.startswith("batch")
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    proc.stdout.close()
    seq = pool / "sequences" / "00"
    scratch = seq / ".aux-tmp" / "flow"
    assert not (seq / "flow").exists()  # nothing half-done where the loader looks
    read_sequence(pool, "00")  # and the sequence is valid meanwhile
    done = {p.name: p.stat().st_mtime_ns for p in scratch.glob("*.png")}
    assert 2 <= len(done) < 7 and not list(scratch.glob(".*"))  # whole files only, no temporaries
    time.sleep(0.01)
    s = label_aux(pool, {"flow": DISFlow()}, seqs=["00"], label_size=(12, 20), progress=False)
    assert s.reused == {"flow": len(done)} and s.written == {"flow": 7 - len(done)}
    for name, mtime in done.items():
        assert (seq / "flow" / name).stat().st_mtime_ns == mtime  # not redone
    assert len(list((seq / "flow").glob("*.png"))) == 7 and not (seq / ".aux-tmp").exists()


def test_the_student_trains_on_the_labels(pool):
    """Labels read back by the data loader at the decoder's size; one step moves the flow decoder."""
    from xvo.model import build_model, model_config
    from xvo.model.losses import xvo_loss
    from xvo.train.targets import loss_targets, model_input

    cfg = model_config("small", aux=["flow"], overrides=TINY_MODEL)
    size = tuple(cfg.dense_out_size)
    label_aux(pool, {"flow": DISFlow()}, label_size=size, progress=False)
    ds = SequenceDataset(pool, size=tuple(cfg.input_size), audio_len=0, labels=["flow"], label_size=size)
    batch = torch.utils.data.default_collate([ds[i] for i in (0, 9)])
    assert batch["flow"].shape == (2, 2) + size and bool(batch["flow_valid"].all())
    assert batch["flow"].abs().sum() > 0 and batch["flow_mask"].float().mean() > 0.6
    torch.manual_seed(0)
    net = build_model(cfg).train()
    terms = xvo_loss(net(model_input(batch)), loss_targets(batch), cfg.loss)
    assert terms["flow"] > 0
    terms["total"].backward()
    grads = [p.grad for p in net.decoders["flow"].parameters()]
    assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0


def test_resizing_rules():
    flow = np.zeros((4, 8, 2), np.float32)
    flow[..., 0], flow[..., 1] = 4.0, 2.0
    valid = np.ones((4, 8), bool)
    valid[:, :2] = False  # the left quarter invalid
    f, v = resize_flow(flow, valid, (2, 4))
    assert v.tolist() == [[False, True, True, True]] * 2
    np.testing.assert_allclose(f[v], [[2.0, 1.0]] * 6)  # vectors in pixels of the 2 x 4 grid
    d, dv = resize_depth(np.where(valid, 10.0, 0.0).astype(np.float32), valid, (2, 4))
    np.testing.assert_allclose(d[dv], 10.0)  # metres unchanged, invalid pixels do not leak in
    m = np.zeros((4, 8), np.uint8)
    m[:2, 4:] = 1
    assert resize_mask(m, (2, 4)).tolist() == [[0, 0, 1, 1], [0, 0, 0, 0]]


def test_weights_lookup_never_downloads(tmp_path, monkeypatch):
    from xvo.train.label.weights import find_weights

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))  # torch.hub.get_dir() = $TORCH_HOME/hub
    with pytest.raises(MissingFileError) as e:
        find_weights(None, "maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth", "https://x/m.pth", "Mask R-CNN (COCO)")
    msg = str(e.value)
    assert str(tmp_path / "hub" / "checkpoints" / "maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth") in msg
    assert "--weights FILE" in msg and "--download" in msg
    cached = tmp_path / "hub" / "checkpoints" / "m.pth"
    cached.parent.mkdir(parents=True)
    cached.write_bytes(b"x")
    assert find_weights(None, "m.pth", "https://x/m.pth", "M") == cached
    with pytest.raises(MissingFileError, match=r"nope\.pth: M weights file not found"):
        find_weights(tmp_path / "nope.pth", "m.pth", "https://x/m.pth", "M")


def test_unsafe_or_foreign_weights_files_are_refused(tmp_path):
    from xvo.train.label.weights import load_into, load_state_dict

    evil = tmp_path / "evil.pth"
    torch.save({"w": torch.zeros(1), "f": os.system}, evil)  # a pickle that names a function
    with pytest.raises(InputError, match=r"evil\.pth: not a M weights file"):
        load_state_dict(evil, "M")
    scripted = tmp_path / "scripted.pth"
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), str(scripted))
    with pytest.raises(InputError, match=r"scripted\.pth: refused: a TorchScript archive"):
        load_state_dict(scripted, "M")
    other = tmp_path / "other.pth"
    torch.save({"module.weight": torch.zeros(3, 2)}, other)
    with pytest.raises(InputError, match=r"other\.pth: does not hold L weights: 1 missing \(e\.g\. \['bias'\]\); "
                       r"1 of another shape \(e\.g\. weight: \(3, 2\) vs \(2, 2\)\)"):
        load_into(torch.nn.Linear(2, 2), other, "L")


def test_label_without_a_model_or_tasks_uses_the_shipped_teacher(pool, capsys):
    assert main(["label", "--data", str(pool), "--quiet"]) == 0
    assert "the shipped default model" in capsys.readouterr().out
    assert (pool / "pseudo" / "00" / "labels.npz").is_file()


def test_cli_errors_are_one_line(pool, capsys):
    assert main(["label", "--data", str(pool), "--aux", "flow,sky"]) == 2
    assert "subset of seg, flow, depth" in capsys.readouterr().err
    assert main(["label", "--data", str(pool), "--aux", "depth", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--depth-weights FILE" in err and "best_model_nyu.ckpt" in err
    assert main(["label", "--data", str(pool), "--aux", "flow", "--flow", "farneback"]) == 2
    assert "unknown flow labeller 'farneback'" in capsys.readouterr().err
    try:
        import torchvision  # noqa: F401
    except Exception:
        assert main(["label", "--data", str(pool), "--aux", "seg"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "pip install 'xvo[labellers]'" in err


def test_cli_labels_flow_at_the_preset_decoder_size(pool, capsys):
    assert main(["label", "--data", str(pool), "--aux", "flow", "--preset", "small", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "flow: dis: wrote 14 files, kept 0 from before (24x40)" in out
    f, _ = read_flow(pool / "sequences" / "01" / "flow" / "000006.png")
    assert f.shape == (24, 40, 2)


def test_make_labeller_names_the_choices():
    with pytest.raises(InputError, match=r"unknown seg labeller 'yolo'; choose from \['maskrcnn'\]"):
        make_labeller("seg", "yolo")
    with pytest.raises(InputError, match="the dis flow labeller has no weights"):
        make_labeller("flow", "dis", weights="x.pth")


def test_dashcam_ingest_then_flow_for_every_pair(tmp_path, capsys):
    from realdata import shared_file

    clip = shared_file("real/dashcam/solidWhiteRight.mp4")
    root = tmp_path / "dash"
    assert main(["ingest", str(clip), "--out", str(root), "--fps", "5", "--max-side", "320", "--quiet"]) == 0
    assert main(["label", "--data", str(root), "--aux", "flow", "--quiet"]) == 0
    (seq,) = [p.name for p in (root / "sequences").iterdir()]
    info = read_sequence(root, seq)
    assert info.has_flow and len(list(info.paths.flow_dir.glob("*.png"))) == info.num_frames - 1 >= 40
    f, v = read_flow(info.paths.flow_dir / "000010.png")
    assert f.shape == (96, 160, 2) and v.mean() > 0.8
    assert np.median(np.linalg.norm(f[v], axis=-1)) > 0.05  # a moving car: the road flows


def test_missing_aux_weights_fail_before_the_pose_pass(pool, tmp_path, capsys):
    """`xvo label --model M --aux depth` without depth weights: the error comes first, and the
    teacher has not labelled anything (it used to run the whole pose pass, then fail)."""
    from xvo.data.pseudo import pseudo_path
    from xvo.model import build_model, model_config

    model = build_model(model_config("small", overrides=TINY_MODEL)).save(tmp_path / "teacher.safetensors")
    assert main(["label", "--data", str(pool), "--model", str(model), "--aux", "depth", "--quiet"]) == 2
    assert "--depth-weights FILE" in capsys.readouterr().err
    assert not any(pseudo_path(pool, s).exists() for s in ("00", "01"))
