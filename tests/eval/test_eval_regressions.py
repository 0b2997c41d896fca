"""Evaluation regressions, one per measured defect (named after it), and the wanted features.

Real-data tests use ../shared/data and skip naming the missing file; the rest run anywhere."""

from __future__ import annotations

import json

import numpy as np
import pytest

from xvo.cli import main
from xvo.errors import InputError
from xvo.eval import (
    STAT_KEYS,
    RPESettings,
    associate,
    evaluate,
    evaluate_detailed,
    evaluate_methods,
    rotation_angles,
    rpe_pairs,
    statistics,
)
from xvo.eval.report import format_latex, format_markdown, format_stats, format_table
from xvo.geometry import so3_exp
from xvo.trajectory import orthonormalize, read_kitti, write_kitti, write_tum

ORB = "reference/kitti00_orbslam2_stereo.txt"
GT00 = "trajectories/kitti/00.txt"


@pytest.fixture
def orb(real, tmp_path):
    """KITTI 00 ground truth and ORB-SLAM2 as the KITTI files and as TUM copies (10 Hz)."""
    gt_k, pred_k = real(GT00), real(ORB)
    G, P = read_kitti(gt_k), read_kitti(pred_k)
    t = np.arange(len(G)) * 0.1
    write_tum(tmp_path / "gt.tum", t, G)
    write_tum(tmp_path / "pred.tum", t, P)
    return gt_k, pred_k, tmp_path / "gt.tum", tmp_path / "pred.tum"


# ----------------------------------------------------------------------------- defect 1


def test_rpe_rotation_independent_of_file_format(orb):
    """The rotations of a KITTI file are orthonormal to 6-9 digits: arccos of the trace clipped
    5.9 % of KITTI 00's pairs to 0 deg (0.058956 deg instead of evo's 0.059583)."""
    gt_k, pred_k, gt_t, pred_t = orb
    for align in ("none", "sim3"):
        k = evaluate(gt_k, pred_k, align=align)["sequences"]["00"]
        t = evaluate(gt_t, pred_t, align=align, seqs=["00"])["sequences"]["00"]
        assert k["rpe_r_stats"]["mean"] == pytest.approx(0.0595834, abs=1e-6)
        for key in ("t_rel", "r_rel", "ate", "rpe_t", "rpe_r", "scale_error", "length_m"):
            assert k[key] == pytest.approx(t[key], rel=1e-9, abs=1e-12), (align, key)
        for key in ("ate_stats", "rpe_t_stats", "rpe_r_stats"):
            for s in STAT_KEYS:
                assert k[key][s] == pytest.approx(t[key][s], rel=1e-8, abs=1e-12), (align, key, s)


def test_rotation_angles_of_a_matrix_stored_to_six_digits():
    rng = np.random.default_rng(0)
    angles = np.radians(rng.uniform(0.001, 0.2, 500))
    axes = rng.normal(size=(500, 3))
    R = so3_exp(axes / np.linalg.norm(axes, axis=1, keepdims=True) * angles[:, None])
    stored = np.round(R, 6) + rng.uniform(-5e-7, 5e-7, R.shape)  # 6 decimals and their rounding
    got = rotation_angles(stored)
    assert np.max(np.abs(got - angles) / angles) < 0.02  # arccos of the trace is off by up to 100 %
    tr = np.clip((np.trace(stored, axis1=1, axis2=2) - 1) / 2, -1, 1)
    assert np.max(np.abs(np.arccos(tr) - angles) / angles) > 0.5
    np.testing.assert_allclose(rotation_angles(R), angles, rtol=1e-9)
    np.testing.assert_allclose(rotation_angles(orthonormalize(np.tile(np.eye(4), (500, 1, 1)))), 0.0)
    big = so3_exp(np.array([[0.0, 0.0, np.pi - 1e-3], [0.0, 3.0, 0.0]]))
    np.testing.assert_allclose(rotation_angles(big), [np.pi - 1e-3, 3.0], rtol=1e-9)


# ----------------------------------------------------------------------------- defect 2


def test_ate_and_rpe_report_every_statistic_and_name_it(traj, capsys, tmp_path):
    gt = traj.curvy(300)
    pred = traj.noisy(gt)
    ev = evaluate_detailed({"a": gt}, {"a": pred})
    row, errs = ev.metrics["sequences"]["a"], ev.sequences["a"].errors
    for key, e in (("ate_stats", errs.ate), ("rpe_t_stats", errs.rpe_t), ("rpe_r_stats", errs.rpe_r)):
        assert list(row[key]) == list(STAT_KEYS)
        assert row[key]["rmse"] == pytest.approx(np.sqrt(np.mean(e**2)))
        assert row[key]["median"] == pytest.approx(np.median(e)) and row[key]["sse"] == pytest.approx(e @ e)
        assert row[key]["std"] == pytest.approx(np.std(e)) and row[key]["max"] == pytest.approx(e.max())
    assert row["ate"] == row["ate_stats"]["rmse"] and row["rpe_t"] == row["rpe_t_stats"]["mean"]
    table = format_table(ev.metrics)
    assert "ate_rmse_m" in table and "rpe_t_mean_m" in table and "rpe_r_mean_deg" in table
    assert "ate_median_m" in format_table(ev.metrics, "median")
    assert "rmse" in format_stats(ev.metrics) and "sse" in format_stats(ev.metrics)
    assert statistics(np.zeros(0)) == dict.fromkeys(STAT_KEYS)


def test_rpe_delta_in_frames_and_metres(traj):
    gt = traj.straight_line(101, step=1.0)  # 1 m per frame
    i, j = rpe_pairs(gt, 10, "frames")
    assert list(i) == list(range(0, 91, 10)) and list(j - i) == [10] * 10
    i, j = rpe_pairs(gt, 10, "frames", all_pairs=True)
    assert len(i) == 91 and list(j - i) == [10] * 91
    i, j = rpe_pairs(gt, 25, "m")
    assert list(i) == [0, 25, 50, 75] and list(j) == [25, 50, 75, 100]
    i, j = rpe_pairs(gt, 25.4, "m", all_pairs=True)  # nearest to 25.4 m, kept within 10 %
    assert list(i) == list(range(78)) and list(j[:76] - i[:76]) == [25] * 76 and list(j[76:]) == [100, 100]
    with pytest.raises(ValueError, match="whole number"):
        rpe_pairs(gt, 2.5, "frames")
    # through evaluate: a 1.25x scale gives 0.25 m of error per metre of delta
    pred = gt.copy()
    pred[:, :3, 3] *= 1.25
    row = evaluate({"l": gt}, {"l": pred}, rpe=RPESettings(10, "m", pairs_from="gt"))["sequences"]["l"]
    assert row["rpe_pairs"] == 10 and row["rpe_t_stats"]["mean"] == pytest.approx(2.5)
    row = evaluate({"l": gt}, {"l": pred}, rpe=RPESettings(10, "m"))["sequences"]["l"]  # the prediction's path
    assert row["rpe_pairs"] == 12 and row["rpe_t_stats"]["mean"] == pytest.approx(2.0)


def test_rpe_delta_options_on_the_command_line(traj, tmp_path, capsys):
    gt = traj.curvy(300)
    write_kitti(tmp_path / "gt.txt", gt)
    write_kitti(tmp_path / "pred.txt", traj.noisy(gt))
    out = tmp_path / "ev"
    assert main(["evaluate", "--gt", str(tmp_path / "gt.txt"), "--pred", str(tmp_path / "pred.txt"),
                 "--delta", "20", "--delta-unit", "m", "--all-pairs", "--pairs-from", "gt", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["settings"]["rpe"] == {"delta": 20.0, "unit": "m", "all_pairs": True, "pairs_from": "gt"}
    assert "RPE delta 20.0 m, all pairs" in capsys.readouterr().out
    assert main(["evaluate", "--gt", str(tmp_path / "gt.txt"), "--pred", str(tmp_path / "pred.txt"),
                 "--delta", "1.5"]) == 2
    assert "whole number of frames" in capsys.readouterr().err


# ----------------------------------------------------------------------------- defect 3


def test_tum_prediction_with_dropped_rows_is_associated_by_timestamp(traj, tmp_path):
    gt = traj.curvy(600)
    pred = traj.noisy(gt)
    t = 100.0 + np.arange(600) * 0.1
    keep = np.sort(np.random.default_rng(3).choice(600, 500, replace=False))
    keep[0] = 0  # the same first frame, so that re-basing is the same
    write_tum(tmp_path / "gt.tum", t, gt)
    write_tum(tmp_path / "pred.tum", t[keep] + 0.003, pred[keep])  # a 3 ms jitter
    m = evaluate(tmp_path / "gt.tum", tmp_path / "pred.tum", seqs=["x"])
    inp = m["inputs"]["sequences"]["x"]
    assert (inp["gt_poses"], inp["pred_poses"], inp["matched"], inp["associated_by"]) == (600, 500, 500, "timestamps")
    ref = evaluate({"x": gt[keep]}, {"x": pred[keep]})["sequences"]["x"]
    assert m["sequences"]["x"]["ate"] == pytest.approx(ref["ate"], rel=1e-9)
    assert m["sequences"]["x"]["frames"] == 500
    # an offset beyond the largest difference finds nothing; --t-offset brings it back
    write_tum(tmp_path / "late.tum", t[keep] + 500.0, pred[keep])
    with pytest.raises(InputError, match="no timestamps of prediction .* within 0.01 s"):
        evaluate(tmp_path / "gt.tum", tmp_path / "late.tum", seqs=["x"])
    m2 = evaluate(tmp_path / "gt.tum", tmp_path / "late.tum", seqs=["x"], offset=-500.0)
    assert m2["inputs"]["sequences"]["x"]["matched"] == 500
    assert m2["sequences"]["x"]["ate"] == pytest.approx(ref["ate"], rel=1e-9)


def test_kitti_with_times_file_is_associated_by_timestamp(traj, tmp_path, capsys):
    gt = traj.curvy(300)
    pred = traj.noisy(gt)
    t = np.arange(300) * 0.1
    keep = np.r_[0:100, 150:300]
    write_kitti(tmp_path / "gt.txt", gt)
    write_kitti(tmp_path / "pred.txt", pred[keep])
    (tmp_path / "gt_times.txt").write_text("".join(f"{v:.6e}\n" for v in t))
    (tmp_path / "pred_times.txt").write_text("".join(f"{v:.6e}\n" for v in t[keep]))
    argv = ["evaluate", "--gt", str(tmp_path / "gt.txt"), "--pred", str(tmp_path / "pred.txt"),
            "--gt-times", str(tmp_path / "gt_times.txt"), "--pred-times", str(tmp_path / "pred_times.txt"),
            "--out", str(tmp_path / "ev")]
    assert main(argv) == 0
    assert "associated 250 poses by timestamps (ground truth 300, prediction 250)" in capsys.readouterr().out
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    ref = evaluate({"gt": gt[keep]}, {"gt": pred[keep]})["sequences"]["gt"]
    assert m["sequences"]["gt"]["ate"] == pytest.approx(ref["ate"], rel=1e-9)
    (tmp_path / "short_times.txt").write_text("0\n0.1\n")
    assert main([*argv[:5], "--gt-times", str(tmp_path / "short_times.txt")]) == 2
    assert "times file has 2 times for the 300 poses" in capsys.readouterr().err


def test_associate_follows_evo_rules():
    g = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    p = np.array([0.005, 0.095, 0.3, 0.52])  # 0.52 too far from 0.4
    ig, ip = associate(g, p)
    assert list(ig) == [0, 1, 3] and list(ip) == [0, 1, 2]
    ig, ip = associate(g, np.array([0.15]), max_diff=0.05)  # a tie: the earlier pose
    assert list(ig) == [1] and list(ip) == [0]
    ig, ip = associate(g[[2, 0, 4, 1, 3]], p[:2])  # unsorted stamps still match the nearest
    assert list(ig) == [1, 3] and list(ip) == [0, 1]


# ----------------------------------------------------------------------------- defect 4


def test_two_scale_alignments_are_named_and_differ(orb, traj):
    gt_k, pred_k, _, _ = orb
    ate = {a: evaluate(gt_k, pred_k, align=a)["sequences"]["00"]["ate"] for a in
           ("scale", "scale-origin", "scale-umeyama", "sim3")}
    assert ate["scale"] == ate["scale-origin"] == pytest.approx(7.2238, abs=1e-4)  # kitti-odom-eval --align scale
    assert ate["scale-umeyama"] == pytest.approx(7.3802, abs=1e-4)  # evo -s
    assert evaluate(gt_k, pred_k, align="scale")["align"] == "scale-origin"  # the old name is recorded canonically
    # the Umeyama scale is the one of sim3, applied alone
    gt = traj.curvy(300)
    pred = traj.noisy(gt)
    pred[:, :3, 3] *= 0.6
    s_um = evaluate_detailed({"a": gt}, {"a": pred}, align="scale-umeyama").sequences["a"].pred
    s_sim = evaluate_detailed({"a": gt}, {"a": pred}, align="sim3").sequences["a"].pred
    ratio_um = np.linalg.norm(s_um[-1, :3, 3] - s_um[0, :3, 3]) / np.linalg.norm(pred[-1, :3, 3] - pred[0, :3, 3])
    ratio_sim = np.linalg.norm(s_sim[-1, :3, 3] - s_sim[0, :3, 3]) / np.linalg.norm(pred[-1, :3, 3] - pred[0, :3, 3])
    assert ratio_um == pytest.approx(ratio_sim, rel=1e-9)


# ----------------------------------------------------------------------------- several methods, metrics.json


def test_several_methods_give_one_table_and_overlaid_plots(traj, tmp_path, capsys):
    gt = traj.curvy(400)
    for name, seed in (("a", 1), ("b", 2), ("c", 3)):
        write_kitti(tmp_path / f"{name}.txt", traj.noisy(gt, seed=seed))
    write_kitti(tmp_path / "gt.txt", gt)
    out = tmp_path / "ev"
    argv = ["evaluate", "--gt", str(tmp_path / "gt.txt"), "--pred", *(str(tmp_path / f"{n}.txt") for n in "abc"),
            "--names", "A", "B", "C", "--align", "se3", "--out", str(out), "--plot", "--plot-format", "pdf"]
    assert main(argv) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert list(m["methods"]) == ["A", "B", "C"] and m["settings"]["align"] == "se3"
    assert m["evaluator"]["name"] == "xvo" and m["evaluator"]["version"]
    a = m["methods"]["A"]["inputs"]
    assert a["sequences"]["gt"]["pred"].endswith("a.txt") and a["sequences"]["gt"]["matched"] == 400
    md = (out / "metrics.md").read_text()
    assert md.count("| gt |") == 3 and md.count("| mean |") == 3 and "ATE rmse [m]" in md
    tex = (out / "metrics.tex").read_text()
    assert r"\begin{tabular}{llrrrrrr}" in tex and tex.count(r"\\") == 1 + 6
    assert sorted(p.name for p in out.glob("*.pdf")) == ["gt.pdf", "summary.pdf"]
    assert main([*argv[:-11], "--names", "A", "B", "A"]) == 2
    assert "given twice" in capsys.readouterr().err
    assert main([*argv[:-11], "--names", "A"]) == 2
    assert "1 names for 3 predictions" in capsys.readouterr().err


def test_metrics_json_explains_itself(traj, tmp_path):
    gt = traj.curvy(200)
    write_kitti(tmp_path / "gt.txt", gt)
    write_tum(tmp_path / "p.tum", np.arange(200) * 0.1, traj.noisy(gt))
    m = evaluate(tmp_path / "gt.txt", tmp_path / "p.tum", align="sim3", rpe=RPESettings(5))
    assert m["settings"] == {"protocol": "xvo", "align": "sim3", "format": "auto",
                             "rpe": {"delta": 5, "unit": "frames", "all_pairs": False, "pairs_from": "pred"},
                             "association": {"max_diff_s": 0.01, "offset_s": 0.0}}
    seq = m["inputs"]["sequences"]["gt"]
    assert seq == {"gt": str(tmp_path / "gt.txt"), "pred": str(tmp_path / "p.tum"), "gt_poses": 200,
                   "pred_poses": 200, "matched": 200, "associated_by": "order"}
    assert m["inputs"]["gt"] == str(tmp_path / "gt.txt") and m["sequences"]["gt"]["rpe_pairs"] == 39
    c = evaluate_methods({"s": gt}, [{"s": gt}, {"s": traj.noisy(gt)}], names=["self", "noisy"])
    assert "| s | self |" in format_markdown(c.metrics) and "noisy" in format_latex(c.metrics)
