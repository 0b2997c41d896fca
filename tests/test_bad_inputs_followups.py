"""The library calls behind the bad-input cases of test_bad_inputs.py refuse on their own too
(the commands check first; the functions must refuse without them)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from xvo import layout
from xvo.errors import InputError, MissingFileError
from xvo.model import XVO, model_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_bad_inputs import TINY_MODEL, build_seq  # noqa: E402


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    return XVO(model_config("small", overrides=TINY_MODEL)).eval().save(tmp_path_factory.mktemp("c") / "m.safetensors")


def test_predict_frames_batch_zero_is_refused_not_one_huge_batch(tiny_checkpoint):
    from xvo.infer import predict_frames

    net = XVO.from_pretrained(tiny_checkpoint)
    frames = [np.zeros((40, 64, 3), np.uint8)] * 3
    with pytest.raises(InputError, match="batch size must be at least 1, got 0"):
        predict_frames(net, frames, batch_size=0)


def test_checkpoint_without_sidecar_says_the_sidecar_is_missing(tiny_checkpoint, tmp_path):
    from xvo.model.checkpoint import read_sidecar

    w = tmp_path / "m.safetensors"
    w.write_bytes(tiny_checkpoint.read_bytes())
    with pytest.raises(MissingFileError) as info:
        read_sidecar(w)
    msg = str(info.value)
    assert msg.startswith(str(tmp_path / "m.json")) and "sidecar (model configuration) is missing" in msg
    assert "not found" not in msg


def test_binary_sidecar_is_named(tiny_checkpoint, tmp_path):
    from xvo.model.checkpoint import read_sidecar

    w = tmp_path / "m.safetensors"
    w.write_bytes(tiny_checkpoint.read_bytes())
    (tmp_path / "m.json").write_bytes(b"\x89PNG\xff\x00")
    with pytest.raises(InputError, match=r"m\.json:1: not UTF-8 text"):
        read_sidecar(w)


def test_nan_weights_are_refused_by_every_load(tiny_checkpoint, tmp_path):
    """load_weights itself checks: from_pretrained, resume and init all go through it."""
    from xvo.model.checkpoint import load_weights

    net = XVO.from_pretrained(tiny_checkpoint)
    with torch.no_grad():
        net.head.pose_std.fill_(float("inf"))
    bad = net.save(tmp_path / "bad.safetensors")
    with pytest.raises(InputError, match=r"bad\.safetensors: the weights hold NaN or infinite values in head\.pose_std"):
        XVO.from_pretrained(bad)
    with pytest.raises(InputError, match="NaN or infinite"):
        load_weights(XVO(model_config("small", overrides=TINY_MODEL)), bad)


def test_metrics_json_never_holds_infinity(tmp_path):
    from xvo.eval.report import write_metrics

    row = {"ate": math.inf}
    with pytest.raises(InputError, match=r"metrics\.json: a metric is NaN or infinite"):
        write_metrics(tmp_path, {"protocol": "xvo", "align": "none", "sequences": {"00": row}, "mean": row})
    assert not (tmp_path / "metrics.json").exists()


def test_huge_positions_are_refused_naming_the_prediction():
    from xvo.eval import evaluate

    gt = np.tile(np.eye(4), (4, 1, 1))
    gt[:, 2, 3] = np.arange(4.0)
    pred = gt.copy()
    pred[:, 2, 3] *= 1e300
    with pytest.raises(InputError, match=r"prediction sequence 'a': the metrics overflow"):
        evaluate({"a": gt}, {"a": pred})


@pytest.mark.parametrize(("times", "what"), [([0.0, 0.2, 0.1], "decreasing"), ([0.0, 0.1, 0.1], "duplicate")])
def test_tum_unsorted_or_duplicate_timestamps_name_the_line(tmp_path, times, what):
    from xvo.trajectory import read_tum

    p = tmp_path / "t.tum"
    p.write_text("# header\n" + "".join(f"{t} 0 0 {k} 0 0 0 1\n" for k, t in enumerate(times)))
    with pytest.raises(InputError, match=rf"t\.tum:4: timestamps not strictly increasing \({what}: "):
        read_tum(p)


def test_run_metrics_json_is_valid_json(tmp_path, tiny_checkpoint):
    """A normal run with --gt writes JSON without NaN / Infinity tokens."""
    from xvo.cli import main

    build_seq(tmp_path / "data", "00")
    rc = main(["run", str(tmp_path / "data"), "--model", str(tiny_checkpoint), "--out", str(tmp_path / "o"),
               "--no-plot", "--device", "cpu", "--gt", str(tmp_path / "data" / "poses")])
    assert rc == 0
    json.loads((tmp_path / "o" / "metrics.json").read_text(), parse_constant=lambda c: pytest.fail(c))


def test_synth_does_not_delete_a_pose_file_it_did_not_write(tmp_path, capsys):
    """poses/<seq>.txt beside no sequence (or an empty folder) is someone else's: refused, kept."""
    from test_bad_inputs import Workspace, check_rejected

    ws = Workspace(tmp_path)
    poses = ws.out / "poses" / "00.txt"
    poses.parent.mkdir(parents=True)
    poses.write_text("the user's own poses\n")
    (ws.out / "sequences" / "00").mkdir(parents=True)  # empty: not evidence that synth owns 00
    argv = ["synth", "--preset", "kitti", "--frames", "2", "--scale", "0.05", "--out", str(ws.out), "--no-audio"]
    check_rejected(ws, argv, [str(poses), "xvo synth did not write"], capsys)
    assert poses.read_text() == "the user's own poses\n"


def test_synth_redoes_its_own_interrupted_sequence_with_its_pose_file(tmp_path):
    from xvo.synth.generate import generate_sequence

    sp = layout.SequencePaths(tmp_path, "00")
    generate_sequence("kitti", 2, scale=0.05, out_root=tmp_path, seq_name="00", audio=False)
    meta = json.loads(sp.meta.read_text())
    sp.meta.write_text(json.dumps({**meta, "complete": False}))  # killed before the final meta.json
    generate_sequence("kitti", 2, scale=0.05, out_root=tmp_path, seq_name="00", audio=False)
    assert json.loads(sp.meta.read_text())["complete"] and sp.poses.is_file()
