"""Agreement with evo (``evo_ape`` / ``evo_rpe``, same settings) on ORB-SLAM2 KITTI 00, to 1e-4.

evo is not a dependency of xvo, only of its ``dev`` extra (so CI runs this module); it skips
where evo is not installed (``pip install evo``) and where ../shared/data is absent."""

from __future__ import annotations

import copy

import numpy as np
import pytest

evo_metrics = pytest.importorskip("evo.core.metrics", reason="evo is not installed (pip install evo)")
from evo.core import sync  # noqa: E402
from evo.core.trajectory import PosePath3D  # noqa: E402
from evo.tools import file_interface  # noqa: E402

from xvo.eval import STAT_KEYS, RPESettings, evaluate, evaluate_detailed  # noqa: E402
from xvo.trajectory import read_kitti, write_tum  # noqa: E402

ORB = "reference/kitti00_orbslam2_stereo.txt"
GT00 = "trajectories/kitti/00.txt"
TOL = 1e-4
Rel = evo_metrics.PoseRelation
Unit = evo_metrics.Unit


@pytest.fixture(scope="module")
def files(shared_data, tmp_path_factory):
    """(gt KITTI, pred KITTI, gt TUM, pred TUM, pred TUM with 100 rows dropped)."""
    gt_k, pred_k = shared_data / GT00, shared_data / ORB
    for p in (gt_k, pred_k):
        if not p.exists():
            pytest.skip(f"real data file not found: {p}")
    tmp = tmp_path_factory.mktemp("evo")
    G, P = read_kitti(gt_k), read_kitti(pred_k)
    t = 1e9 + np.arange(len(G)) * 0.1  # a clock far from 0, as real logs have
    write_tum(tmp / "gt.tum", t, G)
    write_tum(tmp / "pred.tum", t, P)
    drop = np.random.default_rng(12).choice(np.arange(1, len(P)), 100, replace=False)
    keep = np.setdiff1d(np.arange(len(P)), drop)
    write_tum(tmp / "dropped.tum", t[keep] + 0.002, P[keep])
    return gt_k, pred_k, tmp / "gt.tum", tmp / "pred.tum", tmp / "dropped.tum"


def _evo_ape(ref, est, mode: str) -> dict[str, float]:
    est = copy.deepcopy(est)
    if mode != "none":  # evo -a (se3), -as (sim3), -s (scale only)
        est.align(ref, correct_scale=mode in ("sim3", "scale-umeyama"), correct_only_scale=mode == "scale-umeyama")
    m = evo_metrics.APE(Rel.translation_part)
    m.process_data((ref, est))
    return m.get_all_statistics()


def _evo_rpe(ref, est, relation, delta=1, unit=Unit.frames, all_pairs=False, correct_scale=False):
    if correct_scale:
        est = copy.deepcopy(est)
        est.align(ref, correct_scale=True)
    m = evo_metrics.RPE(relation, delta, unit, all_pairs=all_pairs)
    m.process_data((ref, est))
    return m.get_all_statistics()


def _same(ours: dict, theirs: dict, what: str) -> None:
    """Every statistic to 1e-4; the sse, a sum over up to 4541 pairs, to 1e-4 or 1e-6 relative
    (evo reads KITTI rotations as they are, 6-9 digits, and inverts them by transposing)."""
    for s in STAT_KEYS:
        rel = 1e-6 if s == "sse" else 0.0
        assert ours[s] == pytest.approx(theirs[s], abs=TOL, rel=rel), f"{what} {s}: {ours[s]} vs evo {theirs[s]}"


@pytest.fixture(scope="module")
def evo_kitti(files):
    return file_interface.read_kitti_poses_file(str(files[0])), file_interface.read_kitti_poses_file(str(files[1]))


@pytest.mark.parametrize("mode", ["none", "se3", "sim3", "scale-umeyama"])
def test_ate_statistics_equal_evo_ape(files, evo_kitti, mode):
    ours = evaluate(files[0], files[1], align=mode)["sequences"]["00"]["ate_stats"]
    _same(ours, _evo_ape(*evo_kitti, mode), f"ATE {mode}")


def test_rpe_statistics_equal_evo_rpe_consecutive_frames(files, evo_kitti):
    row = evaluate(files[0], files[1])["sequences"]["00"]
    _same(row["rpe_t_stats"], _evo_rpe(*evo_kitti, Rel.translation_part), "RPE t")
    _same(row["rpe_r_stats"], _evo_rpe(*evo_kitti, Rel.rotation_angle_deg), "RPE r")
    sim3 = evaluate(files[0], files[1], align="sim3")["sequences"]["00"]  # the scale changes RPE t
    _same(sim3["rpe_t_stats"], _evo_rpe(*evo_kitti, Rel.translation_part, correct_scale=True), "RPE t sim3")


@pytest.mark.parametrize("delta, unit, all_pairs", [(10, "frames", False), (10, "frames", True), (100, "m", False),
                                                    (50, "m", True)])
def test_rpe_statistics_equal_evo_rpe_with_delta(files, evo_kitti, delta, unit, all_pairs):
    row = evaluate(files[0], files[1], rpe=RPESettings(delta, unit, all_pairs))["sequences"]["00"]
    evo_unit = Unit.frames if unit == "frames" else Unit.meters
    _same(row["rpe_t_stats"], _evo_rpe(*evo_kitti, Rel.translation_part, delta, evo_unit, all_pairs), "RPE t")
    _same(row["rpe_r_stats"], _evo_rpe(*evo_kitti, Rel.rotation_angle_deg, delta, evo_unit, all_pairs), "RPE r")


@pytest.mark.parametrize("mode", ["scale-origin", "step-scale"])
def test_alignments_evo_lacks_give_evo_statistics_of_the_aligned_prediction(files, evo_kitti, mode):
    """evo has no kitti-odom-eval scale or step-scale: its metrics of xvo's aligned poses agree."""
    res = evaluate_detailed(files[0], files[1], align=mode).sequences["00"]
    ref = PosePath3D(poses_se3=list(res.gt))
    est = PosePath3D(poses_se3=list(res.pred))
    _same(res.metrics["ate_stats"], _evo_ape(ref, est, "none"), f"ATE {mode}")
    m = evo_metrics.RPE(Rel.translation_part, 10, Unit.frames)
    m.process_data((ref, est))
    row = evaluate_detailed(files[0], files[1], align=mode, rpe=RPESettings(10)).metrics["sequences"]["00"]
    _same(row["rpe_t_stats"], m.get_all_statistics(), f"RPE t {mode}")


def test_tum_copies_and_dropped_rows_equal_evo(files):
    gt_k, pred_k, gt_t, pred_t, dropped = files
    ref = file_interface.read_tum_trajectory_file(str(gt_t))
    for est_file in (pred_t, dropped):
        est = file_interface.read_tum_trajectory_file(str(est_file))
        r, e = sync.associate_trajectories(ref, est, max_diff=0.01)
        ev = evaluate(gt_t, est_file, align="sim3", seqs=["00"])
        row, inp = ev["sequences"]["00"], ev["inputs"]["sequences"]["00"]
        assert inp["matched"] == r.num_poses == (4541 if est_file == pred_t else 4441)
        _same(row["ate_stats"], _evo_ape(r, e, "sim3"), f"ATE sim3 {est_file.name}")
        _same(row["rpe_r_stats"], _evo_rpe(r, e, Rel.rotation_angle_deg), f"RPE r {est_file.name}")
    # and the TUM copy gives the KITTI files' figures
    k = evaluate(gt_k, pred_k, align="sim3")["sequences"]["00"]
    t = evaluate(gt_t, pred_t, align="sim3", seqs=["00"])["sequences"]["00"]
    for key in ("ate_stats", "rpe_t_stats", "rpe_r_stats"):
        _same(k[key], t[key], f"KITTI vs TUM {key}")
