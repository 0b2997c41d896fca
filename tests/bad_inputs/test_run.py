"""`xvo run` on bad inputs, checkpoints and options; `predict_frames` refuses on its own."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from xvo import layout
from xvo.cli import main
from xvo.errors import InputError
from xvo.model import build_model, load_model, model_config

from .corpus import (
    TINY_MODEL,
    Workspace,
    build_seq,
    check_rejected,
    copy_checkpoint,
    nan_checkpoint,
    params,
)


def _run_cases() -> list:
    def frames(ws):
        build_seq(ws.p("data"), "00")
        return layout.SequencePaths(ws.p("data"), "00").dir

    def argv(ws, src, model, *extra):
        return ["run", str(src), "--model", str(model), "--out", str(ws.out), "--no-plot", "--device", "cpu", *extra]

    def out_is_file(ws, ckpt):
        src = frames(ws)
        ws.out.write_text("x")
        return argv(ws, src, ckpt), [str(ws.out)]

    def device_foo(ws, ckpt):
        return argv(ws, frames(ws), ckpt, "--device", "foo"), ["unknown device 'foo'"]

    def no_sidecar(ws, ckpt):
        m = copy_checkpoint(ws, ckpt)
        m.with_suffix(".json").unlink()
        return argv(ws, frames(ws), m), ["teacher.json", "sidecar (model configuration) is missing"]

    def nan_weights(ws, ckpt):
        return argv(ws, frames(ws), nan_checkpoint(ws, ckpt)), ["nan.safetensors", "NaN or infinite"]

    def batch_zero(ws, ckpt):
        return argv(ws, frames(ws), ckpt, "--batch", "0"), ["--batch"]

    def gt_checked_first(ws, ckpt):
        def nothing_predicted():  # a missing --gt is found before the whole prediction runs
            assert not list(ws.out.glob("*.txt")), sorted(ws.out.iterdir())
        return argv(ws, frames(ws), ckpt, "--gt", str(ws.p("nothere.txt"))), ["nothere.txt"], nothing_predicted

    def name_traversal(ws, ckpt):
        return argv(ws, frames(ws), ckpt, "--name", "../victim/x"), ["--name", "../victim/x"]

    def seqs_traversal(ws, ckpt):
        frames(ws)
        return argv(ws, ws.p("data"), ckpt, "--seqs", "../../victim"), ["../../victim"]

    return [out_is_file, device_foo, name_traversal, seqs_traversal, no_sidecar, nan_weights, batch_zero,
            gt_checked_first]



@pytest.mark.parametrize("case", params(_run_cases()))
def test_run_bad_input(case, tmp_path, capsys, checkpoint):
    ws = Workspace(tmp_path)
    argv, expect, *post = case(ws, checkpoint)
    check_rejected(ws, argv, expect, capsys)
    for check in post:
        check()



@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    return build_model(model_config("small", overrides=TINY_MODEL)).eval().save(tmp_path_factory.mktemp("c") / "m.safetensors")


def test_predict_frames_batch_zero_is_refused_not_one_huge_batch(tiny_checkpoint):
    from xvo.infer import predict_frames

    net = load_model(tiny_checkpoint)
    frames = [np.zeros((40, 64, 3), np.uint8)] * 3
    with pytest.raises(InputError, match="batch size must be at least 1, got 0"):
        predict_frames(net, frames, batch_size=0)


def test_run_metrics_json_is_valid_json(tmp_path, tiny_checkpoint):
    """A normal run with --gt writes JSON without NaN / Infinity tokens."""

    build_seq(tmp_path / "data", "00")
    rc = main(["run", str(tmp_path / "data"), "--model", str(tiny_checkpoint), "--out", str(tmp_path / "o"),
               "--no-plot", "--device", "cpu", "--gt", str(tmp_path / "data" / "poses")])
    assert rc == 0
    json.loads((tmp_path / "o" / "metrics.json").read_text(), parse_constant=lambda c: pytest.fail(c))

