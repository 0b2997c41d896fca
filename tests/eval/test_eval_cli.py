"""``xvo evaluate``: output, files, and one-line errors (exit 2, no traceback) for bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from xvo.cli import main
from xvo.trajectory import write_kitti

XVO = Path(sys.executable).with_name("xvo")


@pytest.fixture
def files(tmp_path, traj):
    """A ground-truth and a prediction KITTI file of 150 poses."""
    gt = traj.curvy(150)
    write_kitti(tmp_path / "gt.txt", gt)
    write_kitti(tmp_path / "pred.txt", traj.noisy(gt))
    return tmp_path / "gt.txt", tmp_path / "pred.txt"


def _one_line_error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("xvo evaluate: error: ")
    return err


def _pred_with(tmp_path, gt_file, line_no, new_line) -> Path:
    lines = gt_file.read_text().splitlines()
    lines[line_no - 1] = new_line
    p = tmp_path / "bad.txt"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_prints_table_and_writes_nothing_without_out(capsys, files, tmp_path):
    gt, pred = files
    assert main(["evaluate", "--gt", str(gt), "--pred", str(pred)]) == 0
    out = capsys.readouterr().out
    assert "protocol: xvo" in out and any(ln.startswith("mean") for ln in out.splitlines())
    assert "ate_rmse_m" in out and "rpe_t_mean_m" in out and "rpe_r_mean_deg" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gt.txt", "pred.txt"]


def test_out_and_plot(capsys, files, tmp_path):
    gt, pred = files
    out = tmp_path / "eval"
    rc = main(["evaluate", "--gt", str(gt), "--pred", str(pred), "--seqs", "s1", "--align", "sim3",
               "--protocol", "devkit", "--out", str(out), "--plot"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert (m["protocol"], m["align"], list(m["sequences"])) == ("devkit", "sim3", ["s1"])
    assert sorted(p.name for p in out.iterdir()) == [
        "metrics.csv", "metrics.json", "metrics.md", "metrics.tex", "s1.png", "summary.png"]


@pytest.mark.parametrize(
    "case, line, message",
    [
        ("columns", "1 0 0 0 0 1 0 0 0 0 1", "expected 12 numbers"),
        ("non-numeric", "1 0 0 0 0 1 0 0 0 0 1 abc", "not a number: 'abc'"),
        ("nan", "1 0 0 0 0 1 0 0 0 0 1 nan", "NaN or infinite"),
        ("inf", "1 0 0 inf 0 1 0 0 0 0 1 0", "NaN or infinite"),
        ("non-orthonormal", "1.2 0 0 0 0 1 0 0 0 0 1 0", "not orthonormal"),
    ],
)
def test_malformed_prediction_line(capsys, files, tmp_path, case, line, message):
    gt, _ = files
    bad = _pred_with(tmp_path, gt, 5, line)
    err = _one_line_error(capsys, ["evaluate", "--gt", str(gt), "--pred", str(bad)])
    assert f"{bad}:5: " in err and message in err


def test_empty_file(capsys, files, tmp_path):
    gt, _ = files
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    assert "empty file" in _one_line_error(capsys, ["evaluate", "--gt", str(gt), "--pred", str(empty)])


def test_mismatched_pose_counts(capsys, files, tmp_path):
    gt, pred = files
    short = tmp_path / "short.txt"
    short.write_text("".join(pred.read_text().splitlines(keepends=True)[:-2]))
    err = _one_line_error(capsys, ["evaluate", "--gt", str(gt), "--pred", str(short)])
    assert f"{gt} has 150 poses" in err and f"{short} has 148" in err and "timestamps" in err


def test_malformed_ground_truth_and_missing_sequence(capsys, files, tmp_path):
    gt, pred = files
    bad = _pred_with(tmp_path, gt, 2, "1 2 3")
    assert f"{bad}:2: " in _one_line_error(capsys, ["evaluate", "--gt", str(bad), "--pred", str(pred)])
    (tmp_path / "preds").mkdir()
    write_kitti(tmp_path / "preds" / "03.txt", np.tile(np.eye(4), (3, 1, 1)))
    err = _one_line_error(capsys, ["evaluate", "--gt", str(tmp_path), "--pred", str(tmp_path / "preds")])
    assert "03.txt without ground truth" in err


def test_out_that_is_a_file_is_an_error(capsys, files):
    gt, pred = files
    err = _one_line_error(capsys, ["evaluate", "--gt", str(gt), "--pred", str(pred), "--out", str(gt)])
    assert "not a directory" in err


def test_plot_without_out_is_an_error(capsys, files):
    gt, pred = files
    assert "--plot needs --out" in _one_line_error(capsys, ["evaluate", "--gt", str(gt), "--pred", str(pred), "--plot"])


def test_acceptance_via_command_line(capsys, real, tmp_path):
    gt, pred = real("trajectories/kitti/00.txt"), real("reference/kitti00_orbslam2_stereo.txt")
    assert main(["evaluate", "--gt", str(gt), "--pred", str(pred), "--protocol", "devkit", "--out", str(tmp_path)]) == 0
    mean = json.loads((tmp_path / "metrics.json").read_text())["mean"]
    assert mean["t_rel"] == pytest.approx(0.700, abs=1e-3) and mean["r_rel"] == pytest.approx(0.253, abs=1e-3)
    assert mean["ate"] == pytest.approx(7.790, abs=1e-3)
    assert "0.700  0.253       7.790" in capsys.readouterr().out


@pytest.mark.skipif(not XVO.exists(), reason=f"console script not installed beside {sys.executable}")
def test_console_script_success_and_one_line_error(files, tmp_path):
    gt, pred = files
    ok = subprocess.run([str(XVO), "evaluate", "--gt", str(gt), "--pred", str(pred)], capture_output=True, text=True)
    assert ok.returncode == 0 and "mean" in ok.stdout and ok.stderr == ""
    bad = _pred_with(tmp_path, gt, 3, "1 0 0 0 0 1 0 0 0 0 1 x")
    r = subprocess.run([str(XVO), "evaluate", "--gt", str(gt), "--pred", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and f"{bad}:3: not a number" in r.stderr
