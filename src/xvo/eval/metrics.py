"""Trajectory error metrics (docs/evaluation.md, "How each figure is computed"), in NumPy.

All functions take absolute camera-to-world poses ``(N, 4, 4)`` as given (no re-basing,
no alignment: :func:`xvo.eval.evaluate` does both first) and return plain floats, or
``None`` where a metric is undefined (a sequence shorter than the shortest segment has
no t_rel; a single pose has no RPE).

- :func:`segment_errors` / :func:`relative_errors`: the KITTI odometry errors over
  segments of 100..800 m, first frames every 10th frame, a segment ending at the first
  frame whose ground-truth distance exceeds the start's by more than L (evaluate_odometry.cpp).
  All segment ends come from one ``np.searchsorted`` on the cumulative distance and all
  segment errors from one batched 4x4 product: no Python loop over frames or lengths.
- :func:`ate_errors` / :func:`ate`: position differences |p_i - g_i| (m); ``ate`` is their RMSE.
- :func:`rpe_pairs` / :func:`rpe_errors` / :func:`rpe`: relative pose errors over pairs
  (i, j) chosen by a delta in frames or metres (evo's rules); ``rpe`` gives the means.
- :func:`statistics`: rmse, mean, median, std, min, max, sse of any error array (evo's set).
- :func:`scale_error`: the paper's two-frame scale error (eq. 10).

Inverses are general (not transposes) as in the devkit, so the figures match it to
rounding even for files whose rotations are orthonormal to 6 digits only. Rotation angles
of RPE errors come from the unit quaternion of the error rotation (:func:`rotation_angles`),
which re-orthonormalises it: arccos of the trace would clip every small error of a matrix
stored to 6-9 digits to 0 (trace > 3), and a KITTI and a TUM copy of one trajectory would
give different RPE. The KITTI segment errors keep the devkit's arccos.

>>> import numpy as np
>>> gt = np.tile(np.eye(4), (301, 1, 1)); gt[:, 2, 3] = np.arange(301.0)  # 1 m steps along z
>>> pred = gt.copy(); pred[:, :3, 3] *= 1.25
>>> round(scale_error(gt, pred), 3)
0.2
>>> t_rel, r_rel = relative_errors(gt, pred)
>>> round(t_rel, 3), r_rel
(25.208, 0.0)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

SEGMENT_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
"""Segment lengths L (m) of the KITTI odometry benchmark."""

FIRST_FRAME_STEP = 10
"""First frames of segments: every 10th frame, whatever the frame rate (the devkit's rule)."""

SCALE_EPS = 1e-4
"""eps of the scale error (paper eq. 10)."""

STANDING_STILL_M = 0.01
"""Ground-truth steps of at most this length (m) are skipped by the scale error."""

_RAD2DEG = 180.0 / math.pi


def as_poses(T: np.ndarray, name: str = "poses") -> np.ndarray:
    """Validate and convert to float64 homogeneous poses (N, 4, 4), N >= 1.

    (N, 3, 4) gets the row 0 0 0 1 appended; a (N, 4, 4) must have it. Raises ValueError."""
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"{name} must be (N, 4, 4) or (N, 3, 4), got {T.shape}")
    if len(T) == 0:
        raise ValueError(f"{name}: no poses")
    if T.shape[1] == 3:
        return np.concatenate([T, np.broadcast_to([[[0.0, 0.0, 0.0, 1.0]]], (len(T), 1, 4))], 1)
    if not (T[:, 3] == [0.0, 0.0, 0.0, 1.0]).all():
        raise ValueError(f"{name}: the last row of every 4x4 pose must be 0 0 0 1")
    return T


def check_pair(gt: np.ndarray, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both as (N, 4, 4) float64 poses (:func:`as_poses`) of equal length, else ValueError."""
    gt, pred = as_poses(gt, "gt poses"), as_poses(pred, "pred poses")
    if len(gt) != len(pred):
        raise ValueError(f"pose counts differ: gt has {len(gt)}, pred has {len(pred)}")
    return gt, pred


def path_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length (N,) of poses (N, 4, 4): dist[0] = 0, dist[i] = dist[i-1] + |t_i - t_{i-1}|."""
    d = np.diff(np.asarray(poses)[:, :3, 3], axis=0)
    steps = np.sqrt((d * d).sum(1))
    return np.concatenate([[0.0], np.cumsum(steps)])


def _rotation_angles(R: np.ndarray) -> np.ndarray:
    """Geodesic angles (M,) in radians of (M, 3, 3), arccos(clip((tr R - 1) / 2, -1, 1)) (the devkit's)."""
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))


def rotation_angles(R: np.ndarray) -> np.ndarray:
    """Rotation angles (M,) in radians of nearly orthonormal matrices (M, 3, 3), in [0, pi].

    The matrix is re-orthonormalised through its unit quaternion (Shepperd's method, the
    estimate scipy's ``Rotation.from_matrix`` and so evo use), then
    angle = 2 atan2(|q_xyz|, |q_w|): accurate for small angles, where arccos of the
    trace loses half the digits and clips to 0 once rounding pushes the trace past 3."""
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = m00 + m11 + m22
    k = np.stack([tr, m00, m11, m22], 1).argmax(1)
    # 4 |q_c| q for the largest component c (unnormalised; only the ratio matters)
    w = np.where(k == 0, 1.0 + tr, np.where(k == 1, R[:, 2, 1] - R[:, 1, 2],
                 np.where(k == 2, R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1])))
    x = np.where(k == 0, R[:, 2, 1] - R[:, 1, 2], np.where(k == 1, 1.0 + m00 - m11 - m22,
                 np.where(k == 2, R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0])))
    y = np.where(k == 0, R[:, 0, 2] - R[:, 2, 0], np.where(k == 1, R[:, 0, 1] + R[:, 1, 0],
                 np.where(k == 2, 1.0 - m00 + m11 - m22, R[:, 1, 2] + R[:, 2, 1])))
    z = np.where(k == 0, R[:, 1, 0] - R[:, 0, 1], np.where(k == 1, R[:, 0, 2] + R[:, 2, 0],
                 np.where(k == 2, R[:, 1, 2] + R[:, 2, 1], 1.0 - m00 - m11 + m22)))
    return 2.0 * np.arctan2(np.sqrt(x * x + y * y + z * z), np.abs(w))


STAT_KEYS: tuple[str, ...] = ("rmse", "mean", "median", "std", "min", "max", "sse")
"""Statistics of an error array, evo's names and definitions (std: population, ddof 0)."""


def statistics(errors: np.ndarray) -> dict[str, float | None]:
    """{rmse, mean, median, std, min, max, sse} of errors (M,); every value None when M = 0.

    >>> statistics(np.array([3.0, 4.0]))["rmse"], statistics(np.array([3.0, 4.0]))["sse"]
    (3.5355339059327378, 25.0)
    """
    e = np.asarray(errors, dtype=np.float64).ravel()
    if e.size == 0:
        return dict.fromkeys(STAT_KEYS)
    sse = float(e @ e)
    return {
        "rmse": math.sqrt(sse / e.size),
        "mean": float(e.mean()),
        "median": float(np.median(e)),
        "std": float(e.std()),
        "min": float(e.min()),
        "max": float(e.max()),
        "sse": sse,
    }


def affine_inverse(T: np.ndarray) -> np.ndarray:
    """General inverse of affine transforms (M, 4, 4) (last row 0 0 0 1) -> (M, 4, 4).

    The 3x3 block is inverted by its adjugate (rows a, b, c: columns b x c, c x a, a x b over
    the determinant), so a slightly non-orthonormal rotation read from a file is inverted
    exactly like ``np.linalg.inv`` does, not transposed, at a fraction of LAPACK's per-matrix cost."""
    m = np.moveaxis(T[:, :3, :], 0, -1)  # (3, 4, M): m[r, c] is one entry of every matrix
    out = np.empty((4, 4, T.shape[0]), dtype=T.dtype)
    for r, (i, j) in enumerate(((1, 2), (2, 0), (0, 1))):  # columns b x c, c x a, a x b
        for c, (k, q) in enumerate(((1, 2), (2, 0), (0, 1))):
            out[c, r] = m[i, k] * m[j, q] - m[i, q] * m[j, k]
    det = m[0, 0] * out[0, 0] + m[0, 1] * out[1, 0] + m[0, 2] * out[2, 0]
    out[:3, :3] /= det
    for r in range(3):
        out[r, 3] = -(out[r, 0] * m[0, 3] + out[r, 1] * m[1, 3] + out[r, 2] * m[2, 3])
    out[3, :3] = 0.0
    out[3, 3] = 1.0
    return np.ascontiguousarray(np.moveaxis(out, -1, 0))


@dataclass(frozen=True)
class SegmentErrors:
    """Errors of every (first frame, length) segment of one or more sequences.

    ``first``, ``last`` (M,) frame indices; ``length`` (M,) nominal L in metres;
    ``t_err`` (M,) translation error per metre (unitless); ``r_err`` (M,) radians per metre.
    """

    first: np.ndarray
    last: np.ndarray
    length: np.ndarray
    t_err: np.ndarray
    r_err: np.ndarray

    def __len__(self) -> int:
        return len(self.length)

    @property
    def t_rel(self) -> float | None:
        """Mean translation error in % (None without segments)."""
        return float(self.t_err.mean() * 100.0) if len(self) else None

    @property
    def r_rel(self) -> float | None:
        """Mean rotation error in degrees per 100 m (None without segments)."""
        return float(self.r_err.mean() * _RAD2DEG * 100.0) if len(self) else None

    def by_length(self, lengths: Sequence[float] = SEGMENT_LENGTHS) -> tuple[np.ndarray, ...]:
        """Per segment length: (lengths (K,), t_rel % (K,), r_rel deg/100 m (K,), counts (K,)).

        Lengths without a segment get NaN errors and count 0."""
        L = np.asarray(lengths, dtype=np.float64)
        k = np.searchsorted(L, self.length)
        counts = np.bincount(k, minlength=len(L))[: len(L)]
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.bincount(k, self.t_err, minlength=len(L))[: len(L)] / counts * 100.0
            r = np.bincount(k, self.r_err, minlength=len(L))[: len(L)] / counts * _RAD2DEG * 100.0
        return L, t, r, counts

    @classmethod
    def concat(cls, parts: Sequence[SegmentErrors]) -> SegmentErrors:
        """Pool the segments of several sequences (the devkit's average)."""
        if not parts:
            e = np.zeros(0)
            return cls(e.astype(int), e.astype(int), e, e, e)
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("first", "last", "length", "t_err", "r_err")))


def segment_ends(
    dist: np.ndarray, lengths: Sequence[float] = SEGMENT_LENGTHS, step: int = FIRST_FRAME_STEP
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments of a cumulative distance (N,): (first (M,), last (M,), length (M,)).

    ``last`` is the first index with dist[last] > dist[first] + L; (first, L) without
    such an index is skipped. Ordered first-frame-major, lengths inner, as the devkit."""
    n = len(dist)
    first = np.arange(0, n, step)
    L = np.asarray(lengths, dtype=np.float64)
    target = dist[first][:, None] + L[None, :]  # (F, K)
    last = np.searchsorted(dist, target.ravel(), side="right").reshape(target.shape)
    valid = last < n
    return (
        np.broadcast_to(first[:, None], last.shape)[valid],
        last[valid],
        np.broadcast_to(L[None, :], last.shape)[valid],
    )


def segment_errors(
    gt: np.ndarray,
    pred: np.ndarray,
    lengths: Sequence[float] = SEGMENT_LENGTHS,
    step: int = FIRST_FRAME_STEP,
) -> SegmentErrors:
    """KITTI segment errors of a prediction (N, 4, 4) against ground truth (N, 4, 4).

    E = inv(inv(P_f) P_l) @ inv(G_f) G_l; t_err = |t_E| / L, r_err = angle(R_E) / L."""
    gt, pred = check_pair(gt, pred)
    return _segment_errors(gt, pred, affine_inverse(gt), affine_inverse(pred), lengths, step)


def _segment_errors(
    gt: np.ndarray, pred: np.ndarray, gt_inv: np.ndarray, pred_inv: np.ndarray,
    lengths: Sequence[float] = SEGMENT_LENGTHS, step: int = FIRST_FRAME_STEP,
) -> SegmentErrors:
    first, last, length = segment_ends(path_distances(gt), lengths, step)
    E = affine_inverse(pred_inv[first] @ pred[last]) @ (gt_inv[first] @ gt[last])
    t = np.sqrt((E[:, :3, 3] ** 2).sum(1))
    return SegmentErrors(first, last, length, t / length, _rotation_angles(E[:, :3, :3]) / length)


def relative_errors(gt: np.ndarray, pred: np.ndarray) -> tuple[float | None, float | None]:
    """(t_rel in %, r_rel in deg/100 m) of one sequence; (None, None) if shorter than 100 m."""
    seg = segment_errors(gt, pred)
    return seg.t_rel, seg.r_rel


def ate_errors(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """Absolute position errors (N,) in metres, |p_i - g_i| of poses (N, 4, 4) as given."""
    gt, pred = check_pair(gt, pred)
    d = pred[:, :3, 3] - gt[:, :3, 3]
    return np.sqrt((d * d).sum(1))


def ate(gt: np.ndarray, pred: np.ndarray) -> float:
    """Absolute trajectory error (m): the RMSE over frames of :func:`ate_errors`."""
    e = ate_errors(gt, pred)
    return float(np.sqrt((e * e).mean()))


def relative_motion(poses: np.ndarray, delta: int = 1, inverses: np.ndarray | None = None) -> np.ndarray:
    """inv(T_i) @ T_{i+delta} of poses (N, 4, 4) -> (N - delta, 4, 4) (general inverse)."""
    T = np.asarray(poses, dtype=np.float64)
    inv = affine_inverse(T[:-delta]) if inverses is None else inverses[:-delta]
    return inv @ T[delta:]


DELTA_UNITS: tuple[str, ...] = ("frames", "m")
"""Units of the RPE delta: frames (index distance) or metres of path length."""

REL_DELTA_TOL = 0.1
"""All pairs in metres: a pair is kept if its path length is within 10 % of delta (evo's)."""


def rpe_pairs(
    poses: np.ndarray, delta: float = 1, unit: str = "frames", all_pairs: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i (M,), j (M,)) of poses (N, 4, 4) for the RPE, by evo's rules.

    ``frames``: consecutive pairs (0, d), (d, 2d), ...; with ``all_pairs`` every (i, i + d).
    ``m``: consecutive pairs end at the first frame whose path length from the pair's start
    reaches delta, and the next pair starts there; with ``all_pairs`` each frame i is paired
    with the later frame whose path length from i is nearest delta, kept if within 10 %.
    The path length is that of ``poses`` (evo: the estimate, unless told the reference)."""
    if unit not in DELTA_UNITS:
        raise ValueError(f"unknown delta unit {unit!r} (expected one of {', '.join(DELTA_UNITS)})")
    if not delta > 0:
        raise ValueError(f"delta must be > 0, got {delta}")
    n = len(poses)
    if unit == "frames":
        if float(delta) != int(delta):
            raise ValueError(f"delta in frames must be a whole number, got {delta}")
        d = int(delta)
        i = np.arange(0, max(n - d, 0)) if all_pairs else np.arange(0, n, d)[:-1]
        return i, i + d
    dist = path_distances(poses)
    if all_pairs:
        i = np.arange(n - 1)
        target = dist[i] + delta
        k = np.clip(np.searchsorted(dist, target, side="left"), i + 1, n - 1)
        # the nearest of k - 1 and k (argmin keeps the first on a tie), never before i + 1
        km1 = np.maximum(k - 1, i + 1)
        pick_lower = np.abs(dist[km1] - target) <= np.abs(dist[k] - target)
        j = np.where(pick_lower, km1, k)
        keep = np.abs(dist[j] - target) <= delta * REL_DELTA_TOL
        return i[keep], j[keep]
    # consecutive: a greedy chain. Each pair's path length is summed from its own start, as
    # evo does, so that a pair ending exactly at delta ends on the same frame.
    d = np.diff(np.asarray(poses)[:, :3, 3], axis=0)
    steps = np.sqrt((d * d).sum(1))  # steps[k]: frame k -> k + 1
    ids = [0]
    while True:
        a = ids[-1]
        guess = int(np.searchsorted(dist, dist[a] + delta, side="right")) + 2  # past the end, slack for rounding
        c = np.cumsum(steps[a:guess])
        k = int(np.searchsorted(c, delta, side="left"))
        if k == len(c) and guess < n - 1:  # rounding beyond the slack: sum the rest
            c = np.cumsum(steps[a:])
            k = int(np.searchsorted(c, delta, side="left"))
        if k == len(c):
            break
        ids.append(a + k + 1)
    ids_a = np.asarray(ids)
    return ids_a[:-1], ids_a[1:]


def rpe_errors(
    gt: np.ndarray, pred: np.ndarray, i: np.ndarray, j: np.ndarray,
    gt_inv: np.ndarray | None = None, pred_inv: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """RPE of pairs (i (M,), j (M,)): translation errors (M,) in m and rotation errors (M,) in deg.

    E = inv(inv(G_i) G_j) @ (inv(P_i) P_j) (evo's and the TUM benchmark's definition); the
    angle of E's rotation is taken after re-orthonormalising it (:func:`rotation_angles`).
    ``gt_inv``/``pred_inv`` (N, 4, 4): precomputed inverses of all poses, if at hand."""
    gi = affine_inverse(gt[i]) if gt_inv is None else gt_inv[i]
    pi = affine_inverse(pred[i]) if pred_inv is None else pred_inv[i]
    E = affine_inverse(gi @ gt[j]) @ (pi @ pred[j])
    t = np.sqrt((E[:, :3, 3] ** 2).sum(1))
    return t, rotation_angles(E[:, :3, :3]) * _RAD2DEG


def rpe(gt: np.ndarray, pred: np.ndarray, delta: int = 1) -> tuple[float | None, float | None]:
    """Relative pose error over all pairs (i, i + delta): (mean translation m, mean rotation deg).

    E_i = inv(inv(G_i) G_{i+d}) @ inv(P_i) P_{i+d}. (None, None) with fewer than delta + 1 poses.
    :func:`rpe_pairs` and :func:`rpe_errors` give the other pairings and every statistic."""
    gt, pred = check_pair(gt, pred)
    if delta < 1:
        raise ValueError(f"delta must be >= 1, got {delta}")
    if len(gt) <= delta:
        return None, None
    i = np.arange(len(gt) - delta)
    t, r = rpe_errors(gt, pred, i, i + delta)
    return float(t.mean()), float(r.mean())


def step_lengths(poses: np.ndarray) -> np.ndarray:
    """Translation lengths (N-1,) of consecutive relative poses inv(T_i) @ T_{i+1}."""
    t = relative_motion(poses)[:, :3, 3]
    return np.sqrt((t * t).sum(1))


def _scale_error(g: np.ndarray, p: np.ndarray, eps: float, min_step: float) -> float | None:
    keep = g > min_step
    if not keep.any():
        return None
    r = (g[keep] + eps) / (p[keep] + eps)
    return float((1.0 - np.minimum(r, 1.0 / r)).mean())


def scale_error(
    gt: np.ndarray, pred: np.ndarray, eps: float = SCALE_EPS, min_step: float = STANDING_STILL_M
) -> float | None:
    """Mean two-frame scale error (paper eq. 10), unitless in [0, 1).

    se_i = 1 - min((g + eps) / (p + eps), (p + eps) / (g + eps)) with g, p the ground-truth
    and predicted step lengths; steps with g <= min_step are skipped. None if none is left."""
    gt, pred = check_pair(gt, pred)
    return _scale_error(step_lengths(gt), step_lengths(pred), eps, min_step)


@dataclass(frozen=True)
class RPESettings:
    """How RPE pairs are chosen: ``delta`` in ``unit`` (frames | m), every pair or
    consecutive ones, path length of the prediction (evo's default) or of the ground truth."""

    delta: float = 1
    unit: str = "frames"
    all_pairs: bool = False
    pairs_from: str = "pred"

    def __post_init__(self) -> None:
        if self.unit not in DELTA_UNITS:
            raise ValueError(f"unknown RPE delta unit {self.unit!r} (expected one of: {', '.join(DELTA_UNITS)})")
        if not (math.isfinite(self.delta) and self.delta > 0) or (
                self.unit == "frames" and float(self.delta) != int(self.delta)):
            raise ValueError(f"RPE delta must be > 0 (a whole number of frames), got {self.delta} {self.unit}")
        if self.pairs_from not in ("pred", "gt"):
            raise ValueError(f"RPE pairs_from must be 'pred' or 'gt', got {self.pairs_from!r}")

    def as_dict(self) -> dict[str, object]:
        d = int(self.delta) if self.unit == "frames" else float(self.delta)
        return {"delta": d, "unit": self.unit, "all_pairs": self.all_pairs, "pairs_from": self.pairs_from}


@dataclass(frozen=True)
class SequenceErrors:
    """Per-frame and per-pair errors of one sequence.

    ``ate`` (N,) m; ``rpe_i``, ``rpe_j`` (M,) pair indices; ``rpe_t`` (M,) m; ``rpe_r`` (M,) deg."""

    ate: np.ndarray
    rpe_i: np.ndarray
    rpe_j: np.ndarray
    rpe_t: np.ndarray
    rpe_r: np.ndarray


def sequence_metrics(
    gt: np.ndarray, pred: np.ndarray, rpe_settings: RPESettings | None = None, with_errors: bool = False
) -> tuple[SegmentErrors, dict[str, object]] | tuple[SegmentErrors, dict[str, object], SequenceErrors]:
    """Every metric of one sequence, sharing the inverses and relative motions between them.

    Returns (segment errors, row) with row = {"ate" (RMSE m), "rpe_t" (mean m), "rpe_r"
    (mean deg), "scale_error", "rpe_pairs", "ate_stats", "rpe_t_stats", "rpe_r_stats"}
    (each ``*_stats`` the :func:`statistics` dict), and the :class:`SequenceErrors` as a third
    item with ``with_errors``. With the default settings identical to :func:`segment_errors`,
    :func:`ate`, :func:`rpe` and :func:`scale_error`."""
    gt, pred = check_pair(gt, pred)
    rs = rpe_settings or RPESettings()
    gt_inv, pred_inv = affine_inverse(gt), affine_inverse(pred)
    seg = _segment_errors(gt, pred, gt_inv, pred_inv)
    d = pred[:, :3, 3] - gt[:, :3, 3]
    ate_e = np.sqrt((d * d).sum(1))
    ate_s = statistics(ate_e)
    if rs.unit == "frames" and int(rs.delta) == 1 and len(gt) > 1:
        i = np.arange(len(gt) - 1)
        j = i + 1
    else:
        i, j = rpe_pairs(pred if rs.pairs_from == "pred" else gt, rs.delta, rs.unit, rs.all_pairs)
    rpe_t, rpe_r = rpe_errors(gt, pred, i, j, gt_inv, pred_inv)
    t_s, r_s = statistics(rpe_t), statistics(rpe_r)
    out: dict[str, object] = {
        "ate": ate_s["rmse"], "rpe_t": t_s["mean"], "rpe_r": r_s["mean"], "scale_error": None,
        "rpe_pairs": len(i), "ate_stats": ate_s, "rpe_t_stats": t_s, "rpe_r_stats": r_s,
    }
    if len(gt) > 1:
        rel_g = relative_motion(gt, 1, gt_inv)
        rel_p = relative_motion(pred, 1, pred_inv)
        g = np.sqrt((rel_g[:, :3, 3] ** 2).sum(1))
        p = np.sqrt((rel_p[:, :3, 3] ** 2).sum(1))
        out["scale_error"] = _scale_error(g, p, SCALE_EPS, STANDING_STILL_M)
    if with_errors:
        return seg, out, SequenceErrors(ate_e, i, j, rpe_t, rpe_r)
    return seg, out
