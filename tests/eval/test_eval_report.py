"""xvo.eval.report (table, metrics.json, metrics.csv) and xvo.eval.plots (PNG figures)."""

from __future__ import annotations

import csv
import json

import pytest
from matplotlib.image import imread

from xvo.eval import METRIC_KEYS, evaluate_detailed
from xvo.eval.plots import plot_evaluation, plot_sequence, top_down_axes
from xvo.eval.report import format_csv, format_table, write_metrics


@pytest.fixture(scope="module")
def evaluation(traj):
    gts = {"long": traj.curvy(400), "short": traj.curvy(30)}  # 30 frames: < 100 m
    preds = {k: traj.noisy(v) for k, v in gts.items()}
    return evaluate_detailed(gts, preds, protocol="xvo")


def test_table_has_every_sequence_and_a_mean_row(evaluation):
    text = format_table(evaluation.metrics)
    lines = text.splitlines()
    assert lines[0].startswith("protocol: xvo")
    assert [ln.split()[0] for ln in lines if ln.split()[0] in ("long", "short", "mean")] == ["long", "short", "mean"]
    short = next(ln for ln in lines if ln.startswith("short")).split()
    assert short[1] == "-" and short[2] == "-"  # t_rel, r_rel undefined below 100 m
    header = lines[1]
    assert all(ln.rstrip() == ln for ln in lines) and len({len(ln) for ln in lines[1:]}) == 1, header


def test_metrics_files(tmp_path, evaluation):
    json_path, csv_path, md_path, tex_path = write_metrics(tmp_path / "out", evaluation.metrics)
    loaded = json.loads(json_path.read_text())
    assert loaded == json.loads(json.dumps(evaluation.metrics))
    assert loaded["sequences"]["short"]["t_rel"] is None
    rows = list(csv.reader(csv_path.open()))
    assert rows[0][: len(METRIC_KEYS) + 3] == ["seq", *METRIC_KEYS, "rpe_pairs", "ate_rmse"]
    assert rows[0][-1] == "rpe_r_sse" and len(rows[0]) == 1 + len(METRIC_KEYS) + 1 + 21
    assert [r[0] for r in rows[1:]] == ["long", "short", "mean"]
    short = dict(zip(rows[0], rows[2], strict=True))
    assert short["t_rel"] == "" and float(short["ate"]) == pytest.approx(loaded["sequences"]["short"]["ate"])
    assert float(dict(zip(rows[0], rows[1], strict=True))["t_rel"]) == loaded["sequences"]["long"]["t_rel"]  # full precision
    assert "| seq | t_rel [%] |" in md_path.read_text() and r"\begin{tabular}" in tex_path.read_text()
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "metrics.csv", "metrics.json", "metrics.md", "metrics.tex"]  # no temp files


def test_csv_text_matches_rows(evaluation):
    text = format_csv(evaluation.metrics)
    assert text.count("\n") == 4 and text.endswith("\n")


@pytest.mark.parametrize("fmt, magic", [("pdf", b"%PDF"), ("svg", b"<?xml")])
def test_plot_format_pdf_and_svg(tmp_path, evaluation, fmt, magic):
    written = plot_evaluation(tmp_path, evaluation, fmt=fmt)
    assert [p.name for p in written] == [f"long.{fmt}", f"short.{fmt}", f"summary.{fmt}"]
    assert all(p.read_bytes()[:5].startswith(magic) for p in written)


def test_plots_write_a_png_per_sequence_and_a_summary(tmp_path, evaluation):
    written = plot_evaluation(tmp_path, evaluation)
    assert [p.name for p in written] == ["long.png", "short.png", "summary.png"]
    for p in written:
        img = imread(p)
        assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 600
        assert img[..., :3].std() > 0.01  # something was drawn
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.png", "short.png", "summary.png"]


def test_plot_sequence_overwrites_atomically(tmp_path, evaluation):
    target = tmp_path / "seq.png"
    target.write_bytes(b"old")
    plot_sequence(target, evaluation.sequences["long"])
    assert target.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_top_down_uses_the_camera_up_axis(tmp_path, traj):
    """Defect 7: a straight path along z used to be drawn as a y-z side view (its flattest axis
    is x); the top-down view leaves out the camera's up axis (KITTI: y) whatever the data."""
    assert top_down_axes() == (0, 2) and top_down_axes("y") == (0, 2)
    assert top_down_axes("z") == (0, 1) and top_down_axes("x") == (1, 2)
    gt = traj.straight_line(200)
    ev = evaluate_detailed({"line": gt}, {"line": traj.noisy(gt)})
    fig_path = plot_sequence(tmp_path / "line.svg", ev.sequences["line"], fmt="svg")
    text = fig_path.read_text()
    assert "x [m]" in text and "z [m]" in text and "y [m]" not in text
