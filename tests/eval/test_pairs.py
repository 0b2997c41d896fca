"""Per-pair figures: errors, the real-clip figures (scale, yaw against no rotation, ATE) and the
speed plausibility of predictions without ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from xvo.eval.pairs import (
    constant_prediction,
    pair_errors,
    real_clip_figures,
    speed_figures,
    speeds,
)
from xvo.geometry import euler_to_rotation, make_pose


def _drive(n: int, step: float = 1.0, yaw_deg: float = 0.0, dtype=np.float64) -> np.ndarray:
    R = euler_to_rotation(np.array([0.0, yaw_deg, 0.0]), degrees=True)
    return np.stack([make_pose(R, np.array([0.0, 0.0, step]))] * n).astype(dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("n", [2, 7])
def test_a_prediction_twice_too_long_reads_scale_two_and_half_the_steps_wrong(dtype, n):
    gt = _drive(n, 0.5, 1.0, dtype)
    pred = _drive(n, 1.0, 1.0, dtype)
    f = real_clip_figures(pred, gt, constant_prediction(gt, n))
    assert f["scale"] == pytest.approx(2.0) and f["step_err"] == pytest.approx(1.0)
    assert f["trans_err"] == pytest.approx(0.5) and f["yaw_err"] == pytest.approx(0.0, abs=1e-5)
    assert f["yaw_err_zero"] == pytest.approx(1.0, rel=1e-5) and f["yaw_ratio"] == pytest.approx(0.0, abs=1e-5)
    # the constant baseline is the truth here (every step alike): a perfect baseline
    assert f["trans_err_const"] == pytest.approx(0.0, abs=1e-6)
    assert f["ate_sim3"] == pytest.approx(0.0, abs=1e-4) and f["ate"] > 0


def test_predicting_no_rotation_has_yaw_ratio_one_and_speed_correlation_is_measured():
    gt = np.concatenate([_drive(5, 0.2, 2.0), _drive(5, 1.0, -1.0)])
    pred = gt.copy()
    pred[:, :3, :3] = np.eye(3)
    f = real_clip_figures(pred, gt, constant_prediction(gt, 10))
    assert f["yaw_ratio"] == pytest.approx(1.0) and f["step_corr"] == pytest.approx(1.0)
    assert f["trans_ratio"] < 1e-9  # translations exact, the constant baseline is not
    assert pair_errors(pred, gt)["yaw_err"] == pytest.approx(1.5)


def test_the_step_line_tells_a_gain_error_from_a_reading_towards_a_typical_speed():
    gt = np.concatenate([_drive(4, 0.2), _drive(4, 0.6), _drive(4, 1.0)])
    gain = gt.copy()
    gain[:, :3, 3] *= 1.25
    shrunk = gt.copy()
    shrunk[:, 2, 3] = 0.3 + 0.5 * gt[:, 2, 3]  # slow steps read long, fast ones short
    f, g = (real_clip_figures(p, gt, constant_prediction(gt, 12)) for p in (gain, shrunk))
    assert f["step_slope"] == pytest.approx(1.25) and f["step_intercept"] == pytest.approx(0.0, abs=1e-9)
    assert g["step_slope"] == pytest.approx(0.5) and g["step_intercept"] == pytest.approx(0.3)
    assert np.isnan(real_clip_figures(gt[:4], gt[:4], gt[:4])["step_slope"])  # one speed: no line


def test_speed_figures_find_a_jump_and_a_reversal():
    rel = _drive(6, 1.0)
    rel[3, 2, 3] = -0.5  # one pair moving backwards, 15 m/s slower at 10 fps
    times = np.arange(7) / 10.0
    f = speed_figures(rel, times)
    assert f["backwards"] == pytest.approx(1 / 6) and f["max_jump"] == pytest.approx(5.0)
    assert f["jumps_over_limit"] == pytest.approx(2 / 5) and f["median"] == pytest.approx(10.0)
    np.testing.assert_allclose(speeds(rel, times), [10, 10, 10, 5, 10, 10])
    assert f["distance"] == pytest.approx(5.5)


@pytest.mark.parametrize("times", [np.arange(3) / 10.0, np.array([0.0, 0.1, 0.1, 0.2])])
def test_speed_figures_need_one_increasing_time_per_frame(times):
    with pytest.raises(ValueError, match="times"):
        speed_figures(_drive(3), times)


# ---------------------------------------------------------------- does the entropy rank the errors


def _noisy_poses(rng, n: int, sigma_t: np.ndarray, sigma_r_deg: np.ndarray):
    """Ground-truth driving steps and predictions off by translation / rotation noise of per-pair scales."""
    from xvo.geometry import euler_to_rotation, make_pose

    gt = make_pose(euler_to_rotation(np.stack([np.zeros(n), rng.normal(0, 1, n), np.zeros(n)], 1), degrees=True),
                   np.stack([np.zeros(n), np.zeros(n), rng.uniform(0.3, 1.2, n)], 1))
    noise = make_pose(euler_to_rotation(rng.normal(0, 1, (n, 3)) * sigma_r_deg[:, None] / np.sqrt(3), degrees=True),
                      rng.normal(0, 1, (n, 3)) * sigma_t[:, None])
    return gt @ noise, gt


@pytest.mark.parametrize("n", [40, 400])
def test_an_entropy_that_follows_the_noise_ranks_the_errors(n):
    """A calibrated uncertainty (entropy rising with each pair's noise scale) gives a positive
    Spearman's rho, a kept half better than the dropped one, and a rising reliability curve; an
    entropy drawn apart from the errors gives none of that."""
    from xvo.eval.pairs import entropy_ranking, per_pair_errors

    rng = np.random.default_rng(0)
    scale = rng.uniform(0.01, 0.3, n)
    pred, gt = _noisy_poses(rng, n, scale, 10 * scale)
    t, r = per_pair_errors(pred, gt)
    good = entropy_ranking(np.log(scale), t, r, bins=4)
    assert good["spearman_trans"] > 0.5 and good["spearman_rot"] > 0.5
    assert good["trans_kept_over_dropped"] < 0.6 and good["rot_kept_over_dropped"] < 0.6
    curve = good["trans_median_by_bin"]
    assert curve[-1] > 2 * curve[0] and (n < 100 or np.all(np.diff(curve) > 0))  # 40 pairs: a noisy middle
    blind = entropy_ranking(rng.normal(size=n), t, r, bins=4)
    assert abs(blind["spearman_trans"]) < 0.35 and 0.6 < blind["trans_kept_over_dropped"] < 1.6


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_per_pair_errors_are_the_translation_distance_and_rotation_angle(dtype):
    from xvo.eval.pairs import per_pair_errors
    from xvo.geometry import euler_to_rotation, make_pose

    gt = np.tile(np.eye(4), (3, 1, 1)).astype(dtype)
    pred = make_pose(euler_to_rotation(np.array([[0, 2.0, 0], [0, 0, 0], [1.0, 0, 0]]), degrees=True),
                     np.array([[0, 0, 0.1], [0.3, 0.4, 0], [0, 0, 0]])).astype(dtype)
    t, r = per_pair_errors(pred, gt)
    np.testing.assert_allclose(t, [0.1, 0.5, 0.0], atol=1e-6)
    np.testing.assert_allclose(r, [2.0, 0.0, 1.0], atol=1e-3)


def test_entropy_ranking_of_a_constant_entropy_is_undefined_not_a_number():
    from xvo.eval.pairs import entropy_ranking

    r = entropy_ranking(np.full(8, -5.0), np.linspace(0, 1, 8), np.linspace(0, 1, 8))
    assert r["spearman_trans"] is None and r["spearman_rot"] is None and r["pairs"] == 8
