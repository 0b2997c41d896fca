"""xvo.eval.align: Umeyama, scale, se3, sim3 and step-scale alignment."""

from __future__ import annotations

import numpy as np
import pytest

from xvo.eval.align import ALIGN_MODES, align, apply_similarity, scale_factor, umeyama
from xvo.eval.metrics import ate, relative_errors, rpe, scale_error
from xvo.geometry import orthonormality_error, so3_exp


def _random_similarity(seed):
    rng = np.random.default_rng(seed)
    return float(rng.uniform(0.3, 3.0)), so3_exp(rng.normal(size=3)), rng.normal(size=3) * 20


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("with_scale", [True, False])
def test_umeyama_recovers_a_known_transform(seed, with_scale):
    s, R, t = _random_similarity(seed)
    if not with_scale:
        s = 1.0
    src = np.random.default_rng(seed + 10).normal(size=(50, 3)) * 10
    dst = s * src @ R.T + t
    s_hat, R_hat, t_hat = umeyama(src, dst, with_scale=with_scale)
    assert s_hat == pytest.approx(s, rel=1e-10)
    np.testing.assert_allclose(R_hat, R, atol=1e-10)
    np.testing.assert_allclose(t_hat, t, atol=1e-8)


def test_umeyama_never_returns_a_reflection():
    src = np.random.default_rng(3).normal(size=(40, 3))
    dst = src * [1.0, 1.0, -1.0]  # a mirror image: best proper rotation, det +1
    _, R, _ = umeyama(src, dst)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert orthonormality_error(R) < 1e-12


def test_umeyama_degenerate_points():
    s, R, t = umeyama(np.ones((4, 3)), np.full((4, 3), 3.0))
    assert s == 1.0 and np.array_equal(R, np.eye(3))
    np.testing.assert_allclose(t, [2.0, 2.0, 2.0])
    with pytest.raises(ValueError, match="N, 3"):
        umeyama(np.ones((4, 2)), np.ones((4, 2)))


def test_umeyama_collinear_points_align_exactly(traj):
    gt = traj.straight_line(50)
    s, R, t = _random_similarity(4)
    pred = apply_similarity(gt, s, R, t)
    assert ate(gt, align(gt, pred, "sim3")) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("mode", ["se3", "sim3"])
def test_umeyama_modes_undo_a_transform_of_the_prediction(traj, mode):
    gt = traj.curvy(400)
    s, R, t = _random_similarity(5)
    pred = apply_similarity(gt, s if mode == "sim3" else 1.0, R, t)
    aligned = align(gt, pred, mode)
    np.testing.assert_allclose(aligned, gt, atol=1e-8)


def test_se3_does_not_change_scale(traj):
    gt = traj.curvy(400)
    pred = gt.copy()
    pred[:, :3, 3] *= 0.5
    assert ate(gt, align(gt, pred, "se3")) > 1.0
    assert ate(gt, align(gt, pred, "sim3")) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("mode", ["scale", "step-scale"])
def test_straight_line_scaled_by_1_25_is_zero_after_scale_alignment(traj, mode):
    gt = traj.straight_line(1001)
    pred = gt.copy()
    pred[:, :3, 3] *= 1.25
    aligned = align(gt, pred, mode)
    t_rel, r_rel = relative_errors(gt, aligned)
    assert t_rel == pytest.approx(0.0, abs=1e-9)
    assert scale_error(gt, aligned) == pytest.approx(0.0, abs=1e-9)


def test_scale_factor_least_squares(traj):
    gt = traj.curvy(300)
    pred = gt.copy()
    pred[:, :3, 3] *= 0.8
    assert scale_factor(gt, pred) == pytest.approx(1.25)
    still = np.tile(np.eye(4), (5, 1, 1))
    assert scale_factor(still, still) == 1.0


def test_step_scale_gives_ground_truth_step_lengths(traj):
    gt = traj.curvy(300)
    pred = traj.noisy(gt, seed=2, scale=0.3)
    aligned = align(gt, pred, "step-scale")
    g = np.linalg.norm((np.linalg.inv(gt[:-1]) @ gt[1:])[:, :3, 3], axis=1)
    a = np.linalg.norm((np.linalg.inv(aligned[:-1]) @ aligned[1:])[:, :3, 3], axis=1)
    np.testing.assert_allclose(a, g, rtol=1e-9)
    assert scale_error(gt, aligned) == pytest.approx(0.0, abs=1e-9)


def test_step_scale_keeps_a_zero_step_zero(traj):
    gt = traj.straight_line(5)
    pred = gt.copy()
    pred[2:, 2, 3] -= 1.0  # the prediction does not move between frames 1 and 2
    aligned = align(gt, pred, "step-scale")
    assert np.isfinite(aligned).all()
    assert aligned[2, 2, 3] == pytest.approx(aligned[1, 2, 3])


def test_step_scale_keeps_rotations_of_non_orthonormal_input(traj):
    """Regression: with transposed inverses the re-integrated orientations drifted, which
    changed r_rel (0.253 -> 0.133 deg/100 m on ORB-SLAM2 KITTI 00)."""
    gt = traj.curvy(2000)
    pred = traj.noisy(gt, seed=4)
    rng = np.random.default_rng(0)
    pred[:, :3, :3] += rng.normal(0, 1e-6, (len(pred), 3, 3))  # as stored with 6-7 digits
    aligned = align(gt, pred, "step-scale")
    np.testing.assert_allclose(aligned[:, :3, :3], pred[:, :3, :3], atol=1e-9)
    assert relative_errors(gt, aligned)[1] == pytest.approx(relative_errors(gt, pred)[1], rel=1e-6)
    assert rpe(gt, aligned)[1] == pytest.approx(rpe(gt, pred)[1], rel=1e-6)


@pytest.mark.parametrize("mode", ALIGN_MODES)
def test_every_mode_leaves_ground_truth_unchanged(traj, mode):
    gt = traj.curvy(300)
    np.testing.assert_allclose(align(gt, gt, mode), gt, atol=1e-9)


@pytest.mark.parametrize("mode", ALIGN_MODES)
def test_every_mode_handles_a_single_pose(mode):
    T = np.eye(4)[None]
    assert align(T, T, mode).shape == (1, 4, 4)


def test_align_does_not_modify_its_input(traj):
    gt = traj.curvy(100)
    pred = traj.noisy(gt)
    before = pred.copy()
    for mode in ALIGN_MODES:
        align(gt, pred, mode)
    assert np.array_equal(pred, before)


def test_unknown_mode_and_shape_mismatch(traj):
    gt = traj.curvy(10)
    with pytest.raises(ValueError, match="unknown alignment 'rigid'"):
        align(gt, gt, "rigid")
    with pytest.raises(ValueError, match="shapes differ"):
        align(gt, gt[:-1], "se3")
