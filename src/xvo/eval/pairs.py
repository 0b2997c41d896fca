"""Per-pair figures of relative poses: errors against the truth, baselines, and plausibility.

A model that ignores its input predicts one motion for every pair; the best such model is the
training set's mean step (:func:`constant_prediction`). Every learning figure of the project is
reported next to it, and every rotation figure next to predicting no rotation at all.

Figures of predicted relative poses against the ground truth (both (N, 4, 4)):

- ``trans_err``: mean ||t_pred - t_gt|| in metres;
- ``step_err``: relative step-length error sum |(||t_pred|| - ||t_gt||)| / sum ||t_gt|| (over
  the distance driven, so standing still does not divide by zero);
- ``yaw_err``: mean |yaw_pred - yaw_gt| in degrees, yaw = rotation about the camera's y axis;
- ``scale`` (:func:`real_clip_figures`): sum ||t_pred|| / sum ||t_gt||, 1 when the distance is right.

:func:`entropy_ranking` says whether a per-pair uncertainty means something: how well it ranks
the errors.

>>> import numpy as np
>>> gt = np.tile(np.eye(4), (4, 1, 1)); gt[:, 2, 3] = [0.5, 1.0, 1.0, 1.5]
>>> e = pair_errors(gt, gt)
>>> float(e["trans_err"]), float(e["step_err"]), float(e["yaw_err"])
(0.0, 0.0, 0.0)
>>> c = constant_prediction(gt, len(gt))  # the mean step, 1 m forward, for every pair
>>> round(float(pair_errors(c, gt)["trans_err"]), 3)
0.25
"""

from __future__ import annotations

import numpy as np

from ..geometry import euler_to_rotation, integrate_relative, make_pose, rotation_to_euler


def pair_errors(pred_rel: np.ndarray, gt_rel: np.ndarray) -> dict[str, float]:
    """Per-pair error figures (module docstring) of (N, 4, 4) relative poses."""
    pred_rel, gt_rel = np.asarray(pred_rel, np.float64), np.asarray(gt_rel, np.float64)
    if pred_rel.shape != gt_rel.shape or pred_rel.ndim != 3 or len(gt_rel) == 0:
        raise ValueError(f"pair_errors: expected two equal (N, 4, 4) arrays, got {pred_rel.shape} and {gt_rel.shape}")
    tp, tg = pred_rel[:, :3, 3], gt_rel[:, :3, 3]
    lp, lg = np.linalg.norm(tp, axis=1), np.linalg.norm(tg, axis=1)
    yaw_p = rotation_to_euler(pred_rel[:, :3, :3], degrees=True)[:, 1]
    yaw_g = rotation_to_euler(gt_rel[:, :3, :3], degrees=True)[:, 1]
    return {
        "trans_err": float(np.linalg.norm(tp - tg, axis=1).mean()),
        "step_err": float(np.abs(lp - lg).sum() / max(lg.sum(), 1e-9)),
        "yaw_err": float(np.abs(yaw_p - yaw_g).mean()),
        "pairs": int(len(gt_rel)),
    }


def mean_motion(train_rel: np.ndarray) -> np.ndarray:
    """(4, 4): the training set's mean step (mean translation, mean Euler angles)."""
    train_rel = np.asarray(train_rel, np.float64)
    t = train_rel[:, :3, 3].mean(0)
    e = rotation_to_euler(train_rel[:, :3, :3], degrees=True).mean(0)
    return make_pose(euler_to_rotation(e, degrees=True), t)


def constant_prediction(train_rel: np.ndarray, n: int) -> np.ndarray:
    """(n, 4, 4): the constant-motion baseline, the training mean step for every pair."""
    return np.tile(mean_motion(train_rel), (n, 1, 1))


def _yaw(rel: np.ndarray) -> np.ndarray:
    return rotation_to_euler(np.asarray(rel, np.float64)[:, :3, :3], degrees=True)[:, 1]


def real_clip_figures(pred_rel: np.ndarray, gt_rel: np.ndarray, baseline_rel: np.ndarray) -> dict[str, float]:
    """Metric figures of a prediction on a clip with ground truth, no alignment, with the baselines.

    ``pred_rel``, ``gt_rel``, ``baseline_rel``: (N, 4, 4) relative poses (``baseline_rel``: the
    constant-motion prediction). Returns :func:`pair_errors` plus ``scale``, ``step_corr``
    (correlation of predicted and true step lengths), ``step_slope`` and ``step_intercept`` (m) of
    the least-squares line predicted = intercept + slope x true step (a gain error moves the slope
    alone; a model unsure of the speed reads every step towards a typical one: intercept > 0,
    slope < 1), ``yaw_err_zero`` (the error of predicting no
    rotation) and ``yaw_ratio``, the constant baseline's ``trans_err_const`` / ``step_err_const`` /
    ``yaw_err_const`` and ``trans_ratio``, and ``ate`` / ``ate_sim3`` (m) of the integrated paths.

    >>> gt = np.tile(np.eye(4), (3, 1, 1)); gt[:, 2, 3] = [0.5, 1.0, 1.5]
    >>> f = real_clip_figures(gt, gt, constant_prediction(gt, 3))
    >>> f["scale"], f["trans_err"], round(f["trans_ratio"], 3)
    (1.0, 0.0, 0.0)
    """
    from .align import align
    from .metrics import ate

    pred_rel, gt_rel = np.asarray(pred_rel, np.float64), np.asarray(gt_rel, np.float64)
    out: dict[str, float] = dict(pair_errors(pred_rel, gt_rel))
    lp, lg = np.linalg.norm(pred_rel[:, :3, 3], axis=1), np.linalg.norm(gt_rel[:, :3, 3], axis=1)
    out["scale"] = float(lp.sum() / max(lg.sum(), 1e-9))
    out["step_corr"] = float(np.corrcoef(lp, lg)[0, 1]) if lp.std() > 0 and lg.std() > 0 else float("nan")
    slope, intercept = np.polyfit(lg, lp, 1) if len(lg) > 1 and lg.std() > 0 else (float("nan"), float("nan"))
    out["step_slope"], out["step_intercept"] = float(slope), float(intercept)
    out["yaw_err_zero"] = float(np.abs(_yaw(gt_rel)).mean())
    out["yaw_ratio"] = out["yaw_err"] / max(out["yaw_err_zero"], 1e-12)
    const = pair_errors(np.asarray(baseline_rel, np.float64), gt_rel)
    out.update({f"{k}_const": const[k] for k in ("trans_err", "step_err", "yaw_err")})
    out["trans_ratio"] = out["trans_err"] / max(out["trans_err_const"], 1e-12)
    gt_poses, pred_poses = integrate_relative(gt_rel), integrate_relative(pred_rel)
    out["ate"] = float(ate(gt_poses, pred_poses))
    out["ate_sim3"] = float(ate(gt_poses, align(gt_poses, pred_poses, "sim3")))
    return out


def speed_figures(rel: np.ndarray, times: np.ndarray, jump_limit: float = 3.0) -> dict[str, float]:
    """Plausibility of a prediction without ground truth: its speed (m/s) over time.

    ``rel``: (N, 4, 4) relative poses; ``times``: (N + 1,) seconds of the frames. Returns the
    distance (m), the speed's median, 5th / 95th percentiles, min and max, the largest change
    between consecutive pairs (``max_jump``, m/s), the fraction of changes over ``jump_limit``, and
    ``backwards``, the fraction of pairs moving backwards (t_z < 0: the camera looks along +z).

    >>> rel = np.tile(np.eye(4), (4, 1, 1)); rel[:, 2, 3] = 1.0
    >>> f = speed_figures(rel, np.arange(5) * 0.5)
    >>> f["median"], f["max_jump"], f["backwards"]
    (2.0, 0.0, 0.0)
    """
    rel, times = np.asarray(rel, np.float64), np.asarray(times, np.float64)
    if len(times) != len(rel) + 1 or len(rel) == 0:
        raise ValueError(f"speed_figures: {len(rel)} pairs need {len(rel) + 1} times, got {len(times)}")
    dt = np.diff(times)
    if (dt <= 0).any():
        raise ValueError("speed_figures: times must increase")
    steps = np.linalg.norm(rel[:, :3, 3], axis=1)
    speed = steps / dt
    jumps = np.abs(np.diff(speed)) if len(speed) > 1 else np.zeros(1)
    return {"distance": float(steps.sum()), "median": float(np.median(speed)),
            "p5": float(np.percentile(speed, 5)), "p95": float(np.percentile(speed, 95)),
            "min": float(speed.min()), "max": float(speed.max()), "max_jump": float(jumps.max()),
            "jumps_over_limit": float((jumps > jump_limit).mean()), "backwards": float((rel[:, 2, 3] < 0).mean()),
            "pairs": int(len(rel))}


def speeds(rel: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(N,) speed in m/s of each of N pairs (``times``: the (N + 1,) frames' seconds)."""
    return np.linalg.norm(np.asarray(rel, np.float64)[:, :3, 3], axis=1) / np.diff(np.asarray(times, np.float64))


__all__ = ["constant_prediction", "mean_motion", "pair_errors", "real_clip_figures", "speed_figures", "speeds"]


def per_pair_errors(pred_rel: np.ndarray, gt_rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) translation errors ||t_pred - t_gt|| (m) and (N,) rotation errors (deg, the angle of
    R_gt^T R_pred) of (N, 4, 4) relative poses."""
    pred_rel, gt_rel = np.asarray(pred_rel, np.float64), np.asarray(gt_rel, np.float64)
    trans = np.linalg.norm(pred_rel[:, :3, 3] - gt_rel[:, :3, 3], axis=1)
    R = np.swapaxes(gt_rel[:, :3, :3], 1, 2) @ pred_rel[:, :3, :3]
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return trans, np.degrees(np.arccos(cos))


def entropy_ranking(entropy: np.ndarray, trans_err: np.ndarray, rot_err: np.ndarray, bins: int = 10) -> dict:
    """How well per-pair entropies (N,) rank per-pair errors (N,): Spearman's rho of the entropy
    with each error (None when either is constant), the mean error of the lower-entropy half over
    the higher half's (``kept_over_dropped``: what a filter at the median entropy achieves; < 1 when
    it keeps the better pairs), and the median error per entropy bin of equal counts (the
    reliability curve: it should rise).

    >>> h = np.arange(10.0); e = np.arange(10.0) / 10
    >>> r = entropy_ranking(h, e, e[::-1].copy(), bins=2)
    >>> round(r["spearman_trans"], 6), round(r["spearman_rot"], 6), r["trans_kept_over_dropped"] < 1
    (1.0, -1.0, True)
    """
    from scipy.stats import spearmanr

    h = np.asarray(entropy, np.float64)
    out: dict = {"pairs": int(len(h))}
    order = np.argsort(h, kind="stable")
    half = len(h) // 2
    for name, err in (("trans", np.asarray(trans_err, np.float64)), ("rot", np.asarray(rot_err, np.float64))):
        ok = len(h) > 2 and np.ptp(h) > 0 and np.ptp(err) > 0
        rho = float(spearmanr(h, err).statistic) if ok else None
        out[f"spearman_{name}"] = rho if rho is None or np.isfinite(rho) else None
        low, high = err[order[:half]], err[order[half:]]
        out[f"{name}_kept_over_dropped"] = float(low.mean() / high.mean()) if half and high.mean() > 0 else None
        out[f"{name}_median_by_bin"] = [float(np.median(err[b])) for b in np.array_split(order, bins) if len(b)]
    out["entropy_bin_edges"] = ([float(h[b[0]]) for b in np.array_split(order, bins) if len(b)] + [float(h.max())]
                                 if len(h) else [])
    return out

