"""Alignment of a predicted trajectory to ground truth before computing metrics.

Modes, applied to the prediction:

- ``none``: unchanged (the paper's protocol for metric-scale methods);
- ``scale-origin``: one factor s = sum(g . p) / sum(p . p) over positions, about the origin
  (the first frame after re-basing), on the translations: kitti-odom-eval's ``--align scale``.
  ``scale`` is accepted as its old name;
- ``scale-umeyama``: the scale of the Umeyama similarity (positions centred, rotation
  fitted), applied alone about the origin: evo's ``-s`` / ``--correct_scale`` without ``-a``;
- ``se3``: Umeyama rigid alignment of the positions (evo ``-a``, kitti-odom-eval ``6dof``);
  ``sim3``: Umeyama with scale (evo ``-as``, kitti-odom-eval ``7dof``);
- ``step-scale``: every predicted relative translation rescaled to the ground-truth step
  length, then re-integrated (how up-to-scale methods such as TartanVO are evaluated).

The two scale factors differ whenever the path does not pass through the origin's
least-squares optimum (ORB-SLAM2 on KITTI 00: ATE 7.224 m vs 7.380 m), so a table must say which.

Both trajectories are expected re-based (frame 0 = identity); :func:`xvo.eval.evaluate`
does that first.

>>> import numpy as np
>>> gt = np.tile(np.eye(4), (5, 1, 1)); gt[:, 0, 3] = np.arange(5.0)
>>> pred = gt.copy(); pred[:, :3, 3] *= 0.5
>>> align(gt, pred, "scale-origin")[:, 0, 3]
array([0., 1., 2., 3., 4.])
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from ..geometry import integrate_relative
from .metrics import affine_inverse

AlignMode = Literal["none", "scale-origin", "scale-umeyama", "se3", "sim3", "step-scale"]
ALIGN_MODES: tuple[str, ...] = ("none", "scale-origin", "scale-umeyama", "se3", "sim3", "step-scale")
ALIGN_ALIASES: dict[str, str] = {"scale": "scale-origin"}
"""Old names accepted for a mode; results always record the canonical name."""


def canonical_mode(mode: str) -> str:
    """The canonical name of an alignment mode (``scale`` -> ``scale-origin``); ValueError if unknown."""
    mode = ALIGN_ALIASES.get(mode, mode)
    if mode not in ALIGN_MODES:
        raise ValueError(f"unknown alignment {mode!r} (expected one of {', '.join(ALIGN_MODES)})")
    return mode

_DEGENERATE = 1e-12  # variance (m^2) below which positions carry no orientation/scale


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ s R src + t (Umeyama 1991) of points (N, 3) -> (s, R (3, 3), t (3,)).

    With ``with_scale=False`` s = 1 (rigid). Points that do not span a direction (N < 2 or
    all equal) give R = I, s = 1 and the translation between the centroids."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"need two (N, 3) point sets of equal shape, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs * xs).sum() / len(src)
    if var_s < _DEGENERATE:
        return 1.0, np.eye(3), mu_d - mu_s
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0  # the nearest proper rotation, not a reflection
    R = (U * S) @ Vt
    s = float((D * S).sum() / var_s) if with_scale else 1.0
    return s, R, mu_d - s * R @ mu_s


def apply_similarity(poses: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Apply x -> s R x + t to poses (N, 4, 4): orientations rotated, positions transformed."""
    out = np.array(poses, dtype=np.float64, copy=True)
    out[:, :3, :3] = R @ out[:, :3, :3]
    out[:, :3, 3] = s * out[:, :3, 3] @ R.T + t
    return out


def scale_factor(gt: np.ndarray, pred: np.ndarray) -> float:
    """s = sum(g . p) / sum(p . p) over positions (1 when the prediction never moves)."""
    g, p = gt[:, :3, 3], pred[:, :3, 3]
    pp = float((p * p).sum())
    return float((g * p).sum()) / pp if pp > _DEGENERATE else 1.0


def step_scale(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """Rescale each predicted relative translation to the ground-truth step length, re-integrate.

    A predicted step of zero length has no direction to scale and stays zero. Relative
    poses use the general inverse (:func:`~xvo.eval.metrics.affine_inverse`, the one the
    metrics use): with rotations stored to 6-9 digits, R^T differs from R^-1 by ~1e-6 and
    the transpose would make the re-integrated orientations drift
    (0.2 m over KITTI 00), whereas inv(T_i) T_{i+1} telescopes back to the input."""
    rel_p = affine_inverse(pred[:-1]) @ pred[1:]
    rel_g = affine_inverse(gt[:-1]) @ gt[1:]
    g = np.linalg.norm(rel_g[:, :3, 3], axis=1)
    p = np.linalg.norm(rel_p[:, :3, 3], axis=1)
    factor = np.divide(g, p, out=np.zeros_like(p), where=p > 0)
    rel_p[:, :3, 3] *= factor[:, None]
    return integrate_relative(rel_p, pred[0])


def align(gt: np.ndarray, pred: np.ndarray, mode: str = "none") -> np.ndarray:
    """The prediction (N, 4, 4) aligned to the ground truth (N, 4, 4) with ``mode``."""
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    if gt.shape != pred.shape:
        raise ValueError(f"gt and pred shapes differ: {gt.shape} vs {pred.shape}")
    mode = canonical_mode(mode)
    if mode == "none":
        return pred.copy()
    if mode in ("scale-origin", "scale-umeyama"):
        out = pred.copy()
        if mode == "scale-origin":
            out[:, :3, 3] *= scale_factor(gt, pred)
        else:
            out[:, :3, 3] *= umeyama(pred[:, :3, 3], gt[:, :3, 3], with_scale=True)[0]
        return out
    if mode in ("se3", "sim3"):
        s, R, t = umeyama(pred[:, :3, 3], gt[:, :3, 3], with_scale=mode == "sim3")
        return apply_similarity(pred, s, R, t)
    return step_scale(gt, pred) if len(pred) > 1 else pred.copy()
