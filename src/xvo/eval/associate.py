"""Association of two trajectories by timestamp (evo's ``nearest_time`` rule, vectorised).

Each pose of the trajectory with fewer poses is matched to the pose of the other whose
timestamp is nearest, if the difference is at most ``max_diff`` seconds after adding
``offset`` to the prediction's timestamps; poses without a match are left out. On a tie
between the poses before and after, the earlier one is taken (as evo does).

>>> import numpy as np
>>> gt_t = np.arange(6) * 0.1
>>> pred_t = np.delete(gt_t, [2, 3]) + 0.004  # two dropped rows and a 4 ms clock offset
>>> associate(gt_t, pred_t)
(array([0, 1, 4, 5]), array([0, 1, 2, 3]))
"""

from __future__ import annotations

import numpy as np

MAX_DIFF_S = 0.01
"""Default largest timestamp difference (s) of an associated pair (evo's ``--t_max_diff``)."""


def _nearest(short: np.ndarray, long: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into short, into long) of matches of each short stamp to the nearest long one."""
    order = None
    if np.any(np.diff(long) < 0):
        order = np.argsort(long, kind="stable")
        long = long[order]
    n = len(long)
    k = np.minimum(np.searchsorted(long, short, side="right"), n - 1)
    ub = long[k] - short
    lb = np.where(k > 0, short - long[np.maximum(k - 1, 0)], np.inf)
    take_ub = (ub <= max_diff) & (ub < lb)
    take_lb = ~take_ub & (lb <= max_diff) & (lb <= ub)
    inside = (short >= long[0] - max_diff) & (short <= long[-1] + max_diff)
    ok = inside & (take_ub | take_lb)
    j = np.where(take_ub, k, k - 1)[ok]
    if order is not None:
        j = order[j]
    return np.nonzero(ok)[0], j


def associate(
    gt_times: np.ndarray, pred_times: np.ndarray, max_diff: float = MAX_DIFF_S, offset: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Matched index pairs (gt (K,), pred (K,)) of timestamps gt (N,) and pred (M,), in seconds.

    ``offset`` is added to the prediction's timestamps before matching. K may be 0."""
    g = np.asarray(gt_times, dtype=np.float64)
    p = np.asarray(pred_times, dtype=np.float64) + offset
    if max_diff < 0:
        raise ValueError(f"max_diff must be >= 0, got {max_diff}")
    if len(g) == 0 or len(p) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    if len(p) > len(g):  # evo starts from the trajectory with fewer poses
        i_g, i_p = _nearest(g, p, max_diff)
    else:
        i_p, i_g = _nearest(p, g, max_diff)
    return i_g, i_p
