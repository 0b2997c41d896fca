"""Trajectory evaluation: KITTI t_rel / r_rel (``xvo`` and ``devkit`` protocols), ATE, RPE,
scale error, alignment modes, tables, metrics.json / metrics.csv and plots.

>>> from xvo.eval import evaluate  # doctest: +SKIP
>>> evaluate("shared/data/trajectories/kitti", "results/", protocol="devkit")["mean"]["t_rel"]  # doctest: +SKIP
"""

from .align import ALIGN_MODES, align, umeyama
from .metrics import (
    SEGMENT_LENGTHS,
    SegmentErrors,
    ate,
    path_distances,
    relative_errors,
    rpe,
    scale_error,
    segment_errors,
)
from .pipeline import (
    METRIC_KEYS,
    PROTOCOLS,
    Evaluation,
    SequenceResult,
    evaluate,
    evaluate_detailed,
    evaluate_sequence,
)

__all__ = [
    "ALIGN_MODES",
    "METRIC_KEYS",
    "PROTOCOLS",
    "SEGMENT_LENGTHS",
    "Evaluation",
    "SegmentErrors",
    "SequenceResult",
    "align",
    "ate",
    "evaluate",
    "evaluate_detailed",
    "evaluate_sequence",
    "path_distances",
    "relative_errors",
    "rpe",
    "scale_error",
    "segment_errors",
    "umeyama",
]
