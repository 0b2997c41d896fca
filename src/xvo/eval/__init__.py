"""Trajectory evaluation: KITTI t_rel / r_rel (``xvo`` and ``devkit`` protocols), ATE and RPE
with evo's statistics (rmse, mean, median, std, min, max, sse), scale error, alignment modes,
timestamp association, several methods at once, tables (text, Markdown, LaTeX),
metrics.json / metrics.csv and plots.

>>> from xvo.eval import evaluate  # doctest: +SKIP
>>> evaluate("shared/data/trajectories/kitti", "results/", protocol="devkit")["mean"]["t_rel"]  # doctest: +SKIP
"""

from .align import ALIGN_MODES, align, canonical_mode, umeyama
from .associate import associate
from .metrics import (
    DELTA_UNITS,
    SEGMENT_LENGTHS,
    STAT_KEYS,
    RPESettings,
    SegmentErrors,
    ate,
    ate_errors,
    path_distances,
    relative_errors,
    rotation_angles,
    rpe,
    rpe_errors,
    rpe_pairs,
    scale_error,
    segment_errors,
    statistics,
)
from .pipeline import (
    METRIC_KEYS,
    PROTOCOLS,
    STATS_METRICS,
    Comparison,
    Evaluation,
    SequenceResult,
    evaluate,
    evaluate_detailed,
    evaluate_methods,
    evaluate_sequence,
)

__all__ = [
    "ALIGN_MODES",
    "DELTA_UNITS",
    "METRIC_KEYS",
    "PROTOCOLS",
    "SEGMENT_LENGTHS",
    "STATS_METRICS",
    "STAT_KEYS",
    "Comparison",
    "Evaluation",
    "RPESettings",
    "SegmentErrors",
    "SequenceResult",
    "align",
    "associate",
    "ate",
    "ate_errors",
    "canonical_mode",
    "evaluate",
    "evaluate_detailed",
    "evaluate_methods",
    "evaluate_sequence",
    "path_distances",
    "relative_errors",
    "rotation_angles",
    "rpe",
    "rpe_errors",
    "rpe_pairs",
    "scale_error",
    "segment_errors",
    "statistics",
    "umeyama",
]
