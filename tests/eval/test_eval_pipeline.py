"""xvo.eval.evaluate: inputs (dirs, files, mappings, TUM), selection, protocols, acceptance."""

from __future__ import annotations

import json

import numpy as np
import pytest

from xvo.errors import InputError
from xvo.eval import METRIC_KEYS, STAT_KEYS, STATS_METRICS, evaluate, evaluate_detailed
from xvo.trajectory import orthonormalize, read_kitti, write_kitti, write_tum

ORB = "reference/kitti00_orbslam2_stereo.txt"
GT00 = "trajectories/kitti/00.txt"


# ----------------------------------------------------------------------------- acceptance (real data)


@pytest.fixture
def orb_files(real):
    return real(GT00), real(ORB)


def test_orbslam2_kitti00_devkit_published_figures(orb_files):
    gt, pred = orb_files
    m = evaluate(gt, pred, protocol="devkit")
    row = m["sequences"]["00"]
    assert m["mean"]["t_rel"] == pytest.approx(0.700, abs=1e-3)
    assert m["mean"]["r_rel"] == pytest.approx(0.253, abs=1e-3)
    assert row["ate"] == pytest.approx(7.790, abs=1e-3)
    assert row["frames"] == 4541
    assert row["length_m"] == pytest.approx(3724.19, abs=0.01)


@pytest.mark.parametrize("mode, expected", [("se3", 1.303), ("sim3", 0.938)])
def test_orbslam2_kitti00_aligned_ate(orb_files, mode, expected):
    gt, pred = orb_files
    assert evaluate(gt, pred, align=mode)["mean"]["ate"] == pytest.approx(expected, abs=1e-3)


@pytest.mark.parametrize("protocol", ["xvo", "devkit"])
@pytest.mark.parametrize("mode", ["none", "scale-origin", "scale-umeyama", "se3", "sim3", "step-scale"])
def test_kitti_ground_truth_against_itself_is_zero(real, mode, protocol):
    gt = real("trajectories/kitti/04.txt")
    m = evaluate(gt, gt, align=mode, protocol=protocol)
    for key in ("t_rel", "ate", "rpe_t", "scale_error"):
        assert m["mean"][key] == pytest.approx(0.0, abs=1e-6), key
    for key in ("r_rel", "rpe_r"):  # arccos near 1: rounding of 1e-16 shows as ~1e-6 deg
        assert m["mean"][key] == pytest.approx(0.0, abs=1e-4), key


def test_vectorised_metrics_match_the_reference_loop_on_a_real_sequence(real, bench):
    """Cross-check against the kitti-odom-eval-style loops of benchmarks/evaluate.py."""
    gt = orthonormalize(read_kitti(real("trajectories/kitti/07.txt")))  # as evaluate does with inputs
    pred = orthonormalize(bench.perturb(gt, seed=7))
    for protocol in ("xvo", "devkit"):
        ref = bench.ref_evaluate({"07": gt}, {"07": pred}, protocol)
        ours = evaluate({"07": gt}, {"07": pred}, protocol=protocol)
        for key, value in ref["sequences"]["07"].items():
            assert ours["sequences"]["07"][key] == pytest.approx(value, abs=1e-9, rel=1e-9), key
        for key, value in ref["mean"].items():
            assert ours["mean"][key] == pytest.approx(value, abs=1e-9, rel=1e-9), key


def test_vectorised_metrics_match_the_reference_loop_on_synthetic_paths(bench, traj):
    gts = {"a": traj.curvy(900, seed=1), "b": traj.curvy(400, step=0.3, seed=2), "c": traj.curvy(1300, seed=3)}
    preds = {k: traj.noisy(v, seed=i) for i, (k, v) in enumerate(gts.items())}
    for protocol in ("xvo", "devkit"):
        ref = bench.ref_evaluate(gts, preds, protocol)
        ours = evaluate(gts, preds, protocol=protocol)
        assert ours["mean"]["t_rel"] == pytest.approx(ref["mean"]["t_rel"], rel=1e-9)
        assert ours["mean"]["r_rel"] == pytest.approx(ref["mean"]["r_rel"], rel=1e-9)
        for s in gts:
            for key, value in ref["sequences"][s].items():
                assert ours["sequences"][s][key] == pytest.approx(value, rel=1e-9, abs=1e-12), (s, key)


@pytest.mark.parametrize("mode, t_rel, se", [("none", 25.0, 0.2), ("scale", 0.0, 0.0), ("scale-origin", 0.0, 0.0),
                                             ("scale-umeyama", 0.0, 0.0), ("step-scale", 0.0, 0.0)])
def test_straight_line_scaled_by_1_25_through_evaluate(traj, mode, t_rel, se):
    gt = traj.straight_line(1001)
    pred = gt.copy()
    pred[:, :3, 3] *= 1.25
    m = evaluate({"line": gt}, {"line": pred}, align=mode)["mean"]
    assert m["t_rel"] == pytest.approx(t_rel, abs=0.3 if t_rel else 1e-9)
    assert m["scale_error"] == pytest.approx(se, abs=1e-3 if se else 1e-9)


# ----------------------------------------------------------------------------- protocols


def test_protocols_differ_only_in_the_mean_of_relative_errors(traj):
    # a long and a short sequence: the devkit pools segments, so the long one weighs more
    gts = {"long": traj.curvy(1500, seed=1), "short": traj.curvy(250, seed=2)}
    preds = {"long": traj.noisy(gts["long"], seed=3, scale=0.01), "short": traj.noisy(gts["short"], seed=4, scale=0.1)}
    x = evaluate_detailed(gts, preds, protocol="xvo")
    d = evaluate_detailed(gts, preds, protocol="devkit")
    assert x.metrics["sequences"] == d.metrics["sequences"]
    rows = x.metrics["sequences"]
    assert x.metrics["mean"]["t_rel"] == pytest.approx((rows["long"]["t_rel"] + rows["short"]["t_rel"]) / 2)
    seg_l, seg_s = x.sequences["long"].segments, x.sequences["short"].segments
    pooled = (seg_l.t_err.sum() + seg_s.t_err.sum()) / (len(seg_l) + len(seg_s)) * 100
    assert d.metrics["mean"]["t_rel"] == pytest.approx(pooled)
    assert d.metrics["mean"]["t_rel"] != pytest.approx(x.metrics["mean"]["t_rel"])
    for key in ("ate", "rpe_t", "rpe_r", "scale_error", "frames", "length_m"):
        assert d.metrics["mean"][key] == x.metrics["mean"][key]


@pytest.mark.parametrize("protocol", ["xvo", "devkit"])
def test_short_sequence_null_t_rel_left_out_of_mean(traj, protocol):
    gts = {"long": traj.curvy(600), "short": traj.straight_line(50)}  # 49 m: no segment
    preds = {"long": traj.noisy(gts["long"]), "short": traj.noisy(gts["short"])}
    m = evaluate(gts, preds, protocol=protocol)
    short = m["sequences"]["short"]
    assert short["t_rel"] is None and short["r_rel"] is None
    assert short["ate"] > 0 and short["scale_error"] is not None
    assert m["mean"]["t_rel"] == pytest.approx(m["sequences"]["long"]["t_rel"])
    assert m["mean"]["ate"] == pytest.approx((short["ate"] + m["sequences"]["long"]["ate"]) / 2)
    assert m["mean"]["frames"] == 650
    json.dumps(m, allow_nan=False)  # null, never NaN


def test_all_sequences_short_gives_null_mean(traj):
    m = evaluate({"a": traj.straight_line(20)}, {"a": traj.straight_line(20)})
    assert m["mean"]["t_rel"] is None and m["mean"]["ate"] == 0.0


def test_structure_of_the_result(traj):
    gt = traj.curvy(300)
    m = evaluate({"00": gt}, {"00": traj.noisy(gt)}, align="sim3", protocol="devkit")
    assert list(m) == ["evaluator", "protocol", "align", "settings", "inputs", "sequences", "mean"]
    assert (m["protocol"], m["align"]) == ("devkit", "sim3")
    keys = [*METRIC_KEYS, "rpe_pairs", *STATS_METRICS]
    assert list(m["sequences"]["00"]) == keys == list(m["mean"])
    assert isinstance(m["sequences"]["00"]["frames"], int) and m["mean"]["rpe_pairs"] == 299
    assert all(isinstance(m["mean"][k], float) for k in METRIC_KEYS if k != "frames")
    for k in STATS_METRICS:
        assert list(m["mean"][k]) == list(STAT_KEYS) and all(isinstance(v, float) for v in m["mean"][k].values())


def test_rebased_before_metrics(traj):
    gt = traj.curvy(300)
    moved = np.linalg.inv(gt[100])[None] @ gt  # the same path in another world frame
    assert evaluate({"a": gt}, {"a": moved})["mean"]["ate"] == pytest.approx(0.0, abs=1e-9)


# ----------------------------------------------------------------------------- inputs


@pytest.fixture
def kitti_dirs(tmp_path, traj):
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    for i, s in enumerate(["00", "01", "02"]):
        gt = traj.curvy(200 + 50 * i, seed=i)
        write_kitti(gt_dir / f"{s}.txt", gt)
        if s != "02":
            write_kitti(pred_dir / f"{s}.txt", traj.noisy(gt, seed=i))
    return gt_dir, pred_dir


def test_directories_evaluate_the_predicted_sequences(kitti_dirs):
    gt_dir, pred_dir = kitti_dirs
    m = evaluate(gt_dir, pred_dir)
    assert list(m["sequences"]) == ["00", "01"]
    assert evaluate(gt_dir, pred_dir, seqs=["01"])["sequences"].keys() == {"01"}


def test_requested_sequence_missing_from_prediction(kitti_dirs):
    gt_dir, pred_dir = kitti_dirs
    with pytest.raises(InputError, match=r"requested sequence 02 missing from prediction .*pred \(has: 00 01\)"):
        evaluate(gt_dir, pred_dir, seqs=["00", "02"])


def test_requested_sequence_missing_from_ground_truth(kitti_dirs):
    gt_dir, pred_dir = kitti_dirs
    with pytest.raises(InputError, match="requested sequence 07 missing from ground truth"):
        evaluate(gt_dir, pred_dir, seqs=["07"])


def test_extra_prediction_file_needs_seqs(kitti_dirs, traj):
    gt_dir, pred_dir = kitti_dirs
    (pred_dir / "notes.txt").write_text("not a trajectory\n")
    with pytest.raises(InputError, match=r"notes\.txt without ground truth .*--seqs"):
        evaluate(gt_dir, pred_dir)
    assert list(evaluate(gt_dir, pred_dir, seqs=["00", "01"])["sequences"]) == ["00", "01"]


def test_single_files_and_mixed(kitti_dirs):
    gt_dir, pred_dir = kitti_dirs
    one = evaluate(gt_dir / "01.txt", pred_dir / "01.txt")
    assert list(one["sequences"]) == ["01"]
    assert evaluate(gt_dir, pred_dir / "01.txt")["sequences"] == one["sequences"]
    assert evaluate(gt_dir / "01.txt", pred_dir)["sequences"] == one["sequences"]
    assert list(evaluate(gt_dir / "01.txt", pred_dir / "01.txt", seqs=["kitti01"])["sequences"]) == ["kitti01"]
    with pytest.raises(InputError, match="single file, so name one sequence"):
        evaluate(gt_dir / "01.txt", pred_dir / "01.txt", seqs=["00", "01"])
    with pytest.raises(InputError, match="has no 02.txt"):
        evaluate(gt_dir / "02.txt", pred_dir)


def test_pose_count_mismatch_names_both_files_and_counts(tmp_path, traj):
    gt = traj.curvy(120)
    write_kitti(tmp_path / "gt.txt", gt)
    write_kitti(tmp_path / "pred.txt", gt[:-3])
    with pytest.raises(InputError) as e:
        evaluate(tmp_path / "gt.txt", tmp_path / "pred.txt")
    msg = str(e.value)
    assert "gt.txt has 120 poses" in msg and "pred.txt has 117" in msg


def test_tum_associated_by_order(tmp_path, traj):
    gt = traj.curvy(300)
    pred = traj.noisy(gt)
    write_kitti(tmp_path / "gt.txt", gt)
    write_tum(tmp_path / "pred.tum", 1000.0 + np.arange(300) * 0.05, pred)  # other clock
    ref = evaluate({"x": gt}, {"x": pred})["sequences"]["x"]
    got = evaluate(tmp_path / "gt.txt", tmp_path / "pred.tum", seqs=["x"])["sequences"]["x"]
    for key in METRIC_KEYS:
        assert got[key] == pytest.approx(ref[key], rel=1e-6, abs=1e-7), key
    with pytest.raises(InputError, match="expected 12 numbers"):
        evaluate(tmp_path / "gt.txt", tmp_path / "pred.tum", fmt="kitti")


def test_mapping_inputs_are_validated(traj):
    gt = traj.curvy(50)
    bad = gt.copy()
    bad[7, 0, 0] = np.nan
    with pytest.raises(InputError, match="prediction sequence 'a': NaN or infinite value in pose 7"):
        evaluate({"a": gt}, {"a": bad})
    bad = gt.copy()
    bad[3, :3, :3] *= 1.1
    with pytest.raises(InputError, match="rotation of pose 3 is not orthonormal"):
        evaluate({"a": gt}, {"a": bad})
    with pytest.raises(InputError, match=r"\(N, 4, 4\)"):
        evaluate({"a": gt}, {"a": gt[:, :2]})
    with pytest.raises(InputError, match="pose counts differ"):
        evaluate({"a": gt}, {"a": gt[:-1]})
    with pytest.raises(InputError, match="empty mapping"):
        evaluate({}, {"a": gt})
    with pytest.raises(InputError, match="not a bare array"):
        evaluate(gt, gt)


def test_bad_options_and_paths(tmp_path, traj):
    gt = {"a": traj.curvy(20)}
    with pytest.raises(InputError, match="unknown alignment"):
        evaluate(gt, gt, align="rigid")
    with pytest.raises(InputError, match="unknown protocol"):
        evaluate(gt, gt, protocol="kitti")
    with pytest.raises(InputError, match="no such file or directory"):
        evaluate(tmp_path / "nope", gt)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"no <seq>\.txt or <seq>\.tum trajectory files"):
        evaluate(tmp_path / "empty", gt)
    with pytest.raises(InputError, match="named twice"):
        evaluate(gt, gt, seqs=["a", "a"])
