"""`xvo evaluate` on broken trajectories and options; the metrics files it writes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from xvo.errors import InputError

from .corpus import (
    BINARY,
    Workspace,
    check_rejected,
    params,
    pose_row,
    traj,
)

# --------------------------------------------------------------------------- evaluate and run


def _kitti_traj(ws: Workspace, name: str, zs: list[float]) -> Path:
    return traj(ws, name, [pose_row(z) for z in zs])


def _tum(ws: Workspace, name: str, times: list[float]) -> Path:
    p = ws.p(name)
    p.write_text("".join(f"{t} 0 0 {k} 0 0 0 1\n" for k, t in enumerate(times)))
    return p


def _evaluate_cases() -> list:
    def argv(ws, gt, pred):
        return ["evaluate", "--gt", str(gt), "--pred", str(pred), "--out", str(ws.out)]

    def gt_binary(ws):
        ws.p("gt.txt").write_bytes(BINARY)
        return argv(ws, ws.p("gt.txt"), _kitti_traj(ws, "pred.txt", [0, 1, 2])), ["gt.txt", "not a text file"]

    def out_is_file(ws):
        ws.out.write_text("x")
        zs = [0.0, 1.0, 2.0, 3.0]
        return argv(ws, _kitti_traj(ws, "gt.txt", zs), _kitti_traj(ws, "pred.txt", zs)), [str(ws.out)]

    def pred_huge(ws):
        return (argv(ws, _kitti_traj(ws, "gt.txt", [0, 1, 2, 3]), _kitti_traj(ws, "pred.txt", [0, 1e300, 2e300, 3e300])),
                ["pred.txt"])

    def tum_unsorted(ws):
        return argv(ws, _tum(ws, "gt.tum", [0.0, 0.2, 0.1, 0.3]), _tum(ws, "pred.tum", [0.0, 0.1, 0.2, 0.3])), ["gt.tum:3"]

    def tum_duplicate(ws):
        return argv(ws, _tum(ws, "gt.tum", [0.0, 0.1, 0.1, 0.3]), _tum(ws, "pred.tum", [0.0, 0.1, 0.2, 0.3])), ["gt.tum:3"]

    def seqs_traversal(ws):
        # --seqs ../victim/x: reading gt/../victim/x.txt is the user's business, but the per-sequence
        # outputs (plots) must not land in OUT/../victim
        zs = [0.0, 1.0, 2.0, 3.0]
        for d in ("gt", "pred"):
            _kitti_traj(ws, f"{d}/a.txt", zs)
        _kitti_traj(ws, "victim/x.txt", zs)
        a = argv(ws, ws.p("gt"), ws.p("pred")) + ["--seqs", "../victim/x", "--plot"]
        return a, ["../victim/x", "missing from ground truth"]

    return [gt_binary, out_is_file, seqs_traversal, pred_huge, tum_unsorted, tum_duplicate]



@pytest.mark.parametrize("case", params(_evaluate_cases()))
def test_evaluate_bad_input(case, tmp_path, capsys):
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)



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


