"""xvo.eval.metrics: the KITTI segment errors, ATE, RPE and scale error."""

from __future__ import annotations

import numpy as np
import pytest

from xvo.eval.metrics import (
    SEGMENT_LENGTHS,
    SegmentErrors,
    affine_inverse,
    ate,
    path_distances,
    relative_errors,
    rpe,
    scale_error,
    segment_ends,
    segment_errors,
    sequence_metrics,
    step_lengths,
)
from xvo.geometry import euler_to_rotation, integrate_relative, make_pose, so3_exp

# ----------------------------------------------------------------------------- segments


def _brute_force_ends(dist, step=10, lengths=SEGMENT_LENGTHS):
    out = []
    for f in range(0, len(dist), step):
        for L in lengths:
            later = [i for i in range(f, len(dist)) if dist[i] > dist[f] + L]
            if later:
                out.append((f, later[0], L))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_segment_ends_match_the_devkit_rule(seed):
    rng = np.random.default_rng(seed)
    steps = rng.choice([0.0, 0.5, 1.0, 2.0, 7.3], size=900)  # includes standing still
    dist = np.concatenate([[0.0], np.cumsum(steps)])
    first, last, length = segment_ends(dist)
    assert list(zip(first.tolist(), last.tolist(), length.tolist(), strict=True)) == _brute_force_ends(dist)


def test_segment_ends_at_first_frame_strictly_past_L():
    # 1 m steps: dist[f] + L is reached exactly at f + L; the segment must end one frame later
    first, last, length = segment_ends(np.arange(250.0))
    assert (last - first == length + 1).all()
    assert set(length.tolist()) == {100.0, 200.0}


def test_short_path_has_no_segment():
    seg = segment_errors(np.tile(np.eye(4), (50, 1, 1)), np.tile(np.eye(4), (50, 1, 1)))
    assert len(seg) == 0 and seg.t_rel is None and seg.r_rel is None
    assert relative_errors(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (3, 1, 1))) == (None, None)


def test_path_distances(traj):
    T = traj.straight_line(11, step=2.5)
    np.testing.assert_allclose(path_distances(T), np.arange(11) * 2.5)
    assert path_distances(T[:1]).tolist() == [0.0]


# ----------------------------------------------------------------------------- acceptance


def test_straight_line_scaled_by_1_25(traj):
    gt = traj.straight_line(1001)
    pred = gt.copy()
    pred[:, :3, 3] *= 1.25
    t_rel, r_rel = relative_errors(gt, pred)
    assert t_rel == pytest.approx(25.0, abs=0.3)
    assert t_rel > 25.0  # segments end past L: the error is over slightly more than L
    assert r_rel == pytest.approx(0.0, abs=1e-12)
    assert scale_error(gt, pred) == pytest.approx(0.2, abs=1e-3)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_ground_truth_against_itself_is_zero(traj, dtype):
    gt = traj.curvy(600).astype(dtype)
    seg, other = sequence_metrics(gt, gt)
    assert len(seg) > 0
    assert seg.t_rel == pytest.approx(0.0, abs=1e-9)
    # arccos near 1 amplifies rounding: 1e-16 in the trace gives ~1e-8 rad
    assert seg.r_rel == pytest.approx(0.0, abs=1e-5)
    assert other["ate"] == 0.0
    assert other["rpe_t"] == pytest.approx(0.0, abs=1e-9)
    assert other["scale_error"] == pytest.approx(0.0, abs=1e-12)


def test_float32_input_gives_the_float64_figures(traj):
    gt, pred = traj.curvy(500), traj.noisy(traj.curvy(500))
    ref = relative_errors(gt, pred)
    got = relative_errors(gt.astype(np.float32), pred.astype(np.float32))
    np.testing.assert_allclose(got, ref, rtol=1e-3)


def test_paper_scale_error_toy_example():
    """Supplementary, Fig. explain: se 0.33 for prediction 1, 0.30 for prediction 2."""
    yaw = np.array([0.0, 90.0, -90.0, 90.0, -90.0])

    def trajectory(yaws, lengths):
        R = euler_to_rotation(np.stack([np.zeros(5), yaws, np.zeros(5)], 1), degrees=True)
        t = np.zeros((5, 3))
        t[:, 2] = lengths
        return integrate_relative(make_pose(R, t))

    gt = trajectory(np.array([0.0, 90.0, -90.0, 90.0, -90.0]), np.full(5, 20.0))
    p1 = trajectory(yaw, np.array([30.0, 30.0, 20.0, 10.0, 10.0]))
    p2 = trajectory(np.array([0.0, 90.0, -90.0, 0.0, 0.0]), np.array([10.0, 40.0, 10.0, 20.0, 20.0]))
    assert scale_error(gt, p1) == pytest.approx(1 / 3, abs=1e-5)
    assert scale_error(gt, p2) == pytest.approx(0.30, abs=1e-5)


# ----------------------------------------------------------------------------- known errors


def test_constant_offset_gives_ate_equal_to_offset(traj):
    gt = traj.curvy(300)
    pred = gt.copy()
    pred[:, :3, 3] += [3.0, 0.0, 4.0]
    assert ate(gt, pred) == pytest.approx(5.0)
    assert rpe(gt, pred)[0] == pytest.approx(0.0, abs=1e-9)  # rigid offset of positions only


def test_rpe_of_a_constant_step_bias(traj):
    gt = traj.straight_line(101)
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    rel[:, 0, 3] += 0.1  # every step 10 cm to the right
    pred = integrate_relative(rel)
    t, r = rpe(gt, pred)
    assert t == pytest.approx(0.1) and r == pytest.approx(0.0, abs=1e-6)
    t5, _ = rpe(gt, pred, delta=5)
    assert t5 == pytest.approx(0.5)


def test_rpe_rotation_in_degrees(traj):
    gt = traj.straight_line(21)
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    rel[:, :3, :3] = so3_exp(np.tile([0.0, np.radians(2.0), 0.0], (20, 1)))
    assert rpe(gt, integrate_relative(rel))[1] == pytest.approx(2.0)


def test_rpe_undefined_for_one_pose():
    assert rpe(np.eye(4)[None], np.eye(4)[None]) == (None, None)
    with pytest.raises(ValueError, match="delta"):
        rpe(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (3, 1, 1)), delta=0)


def test_scale_error_skips_standing_still(traj):
    gt = traj.straight_line(6)
    gt[3:, 2, 3] = gt[3, 2, 3]  # stops after frame 3 (steps of 0 m)
    pred = gt.copy()
    pred[:, :3, 3] *= 2.0
    pred[4:, 2, 3] += 5.0  # wild motion while standing still is not counted
    assert scale_error(gt, pred) == pytest.approx(0.5, abs=1e-4)
    still = np.tile(np.eye(4), (5, 1, 1))
    assert scale_error(still, pred[:5]) is None


def test_step_lengths(traj):
    np.testing.assert_allclose(step_lengths(traj.straight_line(5, 0.7)), [0.7] * 4)


def test_r_rel_of_a_known_heading_drift():
    # ground truth straight; prediction turns 0.005 rad after every metre -> over a segment
    # starting at f and ending at l the relative rotation error is (l - f) * 0.005 rad (< pi: no wrap-around)
    n = 500
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 2, 3] = np.arange(n)
    rel = make_pose(so3_exp(np.tile([0.0, 0.005, 0.0], (n - 1, 1))), np.tile([0.0, 0.0, 1.0], (n - 1, 1)))
    seg = segment_errors(gt, integrate_relative(rel))
    np.testing.assert_allclose(seg.r_err, (seg.last - seg.first) * 0.005 / seg.length, rtol=1e-9)


# ----------------------------------------------------------------------------- helpers


@pytest.mark.parametrize("batch", [1, 7])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_affine_inverse_matches_linalg_inv(batch, dtype):
    rng = np.random.default_rng(batch)
    T = make_pose(so3_exp(rng.normal(size=(batch, 3))), rng.normal(size=(batch, 3)) * 50)
    T[:, :3, :3] += rng.normal(size=(batch, 3, 3)) * 1e-3  # not orthonormal: not a transpose
    T = T.astype(dtype)
    inv = affine_inverse(T)
    assert inv.dtype == dtype and inv.shape == T.shape
    tol = 1e-4 if dtype == np.float32 else 1e-12
    np.testing.assert_allclose(inv, np.linalg.inv(T.astype(np.float64)), atol=tol * 50)


def test_by_length_and_concat(traj):
    gt = traj.curvy(900)
    a = segment_errors(gt, traj.noisy(gt, seed=3))
    L, t, r, counts = a.by_length()
    assert L.tolist() == list(SEGMENT_LENGTHS)
    assert counts.sum() == len(a)
    k = 2
    sel = a.length == L[k]
    assert t[k] == pytest.approx(a.t_err[sel].mean() * 100)
    assert r[k] == pytest.approx(np.degrees(a.r_err[sel].mean()) * 100)
    both = SegmentErrors.concat([a, a])
    assert len(both) == 2 * len(a) and both.t_rel == pytest.approx(a.t_rel)
    empty = SegmentErrors.concat([])
    assert len(empty) == 0 and empty.t_rel is None
    _, t_empty, _, c_empty = empty.by_length()
    assert c_empty.sum() == 0 and np.isnan(t_empty).all()


def test_sequence_metrics_equal_the_separate_functions(traj):
    gt = traj.curvy(800)
    pred = traj.noisy(gt, seed=5)
    seg, other = sequence_metrics(gt, pred)
    assert (seg.t_rel, seg.r_rel) == relative_errors(gt, pred)
    # to the last bits only: the SVD of the alignment may sum in another order (BLAS threads)
    assert other["ate"] == pytest.approx(ate(gt, pred), rel=1e-12)
    assert (other["rpe_t"], other["rpe_r"]) == pytest.approx(rpe(gt, pred), rel=1e-12)
    assert other["scale_error"] == pytest.approx(scale_error(gt, pred), rel=1e-12)


def test_3x4_poses_accepted_and_bad_shapes_rejected(traj):
    gt = traj.curvy(300)
    assert relative_errors(gt[:, :3], gt[:, :3]) == relative_errors(gt, gt)
    with pytest.raises(ValueError, match="pose counts differ"):
        ate(gt, gt[:-1])
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        ate(gt[:, :2], gt[:, :2])
    bad = gt.copy()
    bad[0, 3, 0] = 1.0
    with pytest.raises(ValueError, match="0 0 0 1"):
        ate(bad, gt)
    with pytest.raises(ValueError, match="no poses"):
        ate(gt[:0], gt[:0])
