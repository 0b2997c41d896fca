"""Evaluate predicted trajectories against ground truth: the engine behind ``xvo evaluate``.

Inputs are paths (a directory of ``<seq>.txt`` / ``<seq>.tum`` files, or a single
trajectory file, KITTI or TUM) or mappings ``{seq: (N, 4, 4) array | Trajectory}``. Per
sequence:

1. the two trajectories are paired pose by pose: by timestamp when both have timestamps
   (TUM files, or KITTI files with a times file; :func:`xvo.eval.associate.associate`,
   at most ``max_diff`` seconds apart after adding ``offset`` to the prediction's), else by
   order (then the counts must be equal);
2. every rotation is re-orthonormalised (:func:`xvo.trajectory.orthonormalize`), so a KITTI
   file (6-9 digits) and a TUM copy of it give the same figures;
3. both are re-based (frame 0 = identity; what evo calls ``--align_origin``), the
   prediction is aligned (``align``), then every metric of :mod:`xvo.eval.metrics` is computed.

The result has the structure of ``metrics.json``::

    {"evaluator": {"name": "xvo", "version": ...},
     "protocol": "xvo", "align": "none",
     "settings": {"protocol", "align", "format", "rpe": {"delta", "unit", "all_pairs", "pairs_from"},
                  "association": {"max_diff_s", "offset_s"}},
     "inputs": {"name", "gt", "pred", "sequences": {seq: {"gt", "pred", "gt_poses", "pred_poses",
                                                          "matched", "associated_by"}}},
     "sequences": {"00": {"t_rel": %, "r_rel": deg/100 m, "ate": m (RMSE), "rpe_t": m (mean),
                          "rpe_r": deg (mean), "scale_error": unitless, "frames": N (evaluated),
                          "length_m": m, "rpe_pairs": M,
                          "ate_stats" / "rpe_t_stats" / "rpe_r_stats":
                              {"rmse", "mean", "median", "std", "min", "max", "sse"}}, ...},
     "mean": {...same keys...}}

Mean row: ``xvo`` protocol: t_rel, r_rel are means over the sequences that have segments;
``devkit`` protocol: they are the plain mean over all segments of all sequences (pooled).
In both, ate and every statistic are means over sequences, rpe and scale error the mean
over the sequences where they are defined, frames, rpe_pairs and length_m are totals.
Undefined values are ``None``. Several methods against one ground truth:
:func:`evaluate_methods`.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import InputError
from ..trajectory import Trajectory, orthonormalize, read_times, read_trajectory, rotation_defects
from .align import ALIGN_MODES, canonical_mode
from .align import align as align_poses
from .associate import MAX_DIFF_S, associate
from .metrics import (
    STAT_KEYS,
    RPESettings,
    SegmentErrors,
    SequenceErrors,
    affine_inverse,
    as_poses,
    path_distances,
    sequence_metrics,
)

PROTOCOLS: tuple[str, ...] = ("xvo", "devkit")
FORMATS: tuple[str, ...] = ("auto", "kitti", "tum")
METRIC_KEYS: tuple[str, ...] = (
    "t_rel", "r_rel", "ate", "rpe_t", "rpe_r", "scale_error", "frames", "length_m",
)
"""Scalar keys of every row of metrics.json (and columns of metrics.csv), in table order:
ate is the ATE RMSE, rpe_t and rpe_r the RPE means; every statistic is in ``*_stats``."""
STATS_METRICS: tuple[str, ...] = ("ate_stats", "rpe_t_stats", "rpe_r_stats")
"""Keys of the statistics dicts of a row: ATE (m), RPE translation (m), RPE rotation (deg)."""

Source = str | os.PathLike | Mapping[str, Any]


@dataclass
class SequenceResult:
    """One evaluated sequence: re-based ground truth and aligned prediction (N, 4, 4) of the
    associated poses, its segment errors, per-frame/per-pair errors, timestamps (N,) where
    known, and its metrics row."""

    seq: str
    gt: np.ndarray
    pred: np.ndarray
    segments: SegmentErrors
    metrics: dict[str, Any]
    errors: SequenceErrors | None = None
    times: np.ndarray | None = None


@dataclass
class Evaluation:
    """Everything :func:`evaluate_detailed` computed; ``metrics`` is the metrics.json dict."""

    protocol: str
    align: str
    sequences: dict[str, SequenceResult] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    name: str = "prediction"


@dataclass
class Comparison:
    """Several methods evaluated against one ground truth (:func:`evaluate_methods`)."""

    methods: dict[str, Evaluation]
    metrics: dict[str, Any]


# ----------------------------------------------------------------------------- inputs


def _natural_key(name: str) -> list[Any]:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


@dataclass
class _Side:
    """One side (ground truth or prediction): sequence name -> file path or array."""

    role: str  # "ground truth" | "prediction"
    items: dict[str, Any]
    single: bool  # a single file: its one entry may be paired under any sequence name
    where: str  # for messages: the directory or file, or "the given mapping"


def _list_trajectories(path: Path, fmt: str) -> dict[str, Path]:
    """<seq> -> file of a directory: ``<seq>.txt`` and ``<seq>.tum``; with both, the one of ``fmt``
    (``.txt`` unless fmt is tum)."""
    found: dict[str, dict[str, Path]] = {}
    for p in path.iterdir():
        if p.suffix in (".txt", ".tum") and p.is_file():
            found.setdefault(p.stem, {})[p.suffix] = p
    pick = (".tum", ".txt") if fmt == "tum" else (".txt", ".tum")
    return {stem: next(by[ext] for ext in pick if ext in by) for stem, by in found.items()}


def _side(source: Source, role: str, fmt: str = "auto") -> _Side:
    if isinstance(source, Mapping):
        if not source:
            raise InputError(f"{role}: empty mapping, no sequences")
        return _Side(role, {str(k): v for k, v in source.items()}, False, f"the {role} mapping")
    if isinstance(source, np.ndarray | Trajectory):
        raise InputError(f"{role}: pass a path or a mapping {{seq: poses}}, not a bare array")
    path = Path(source)
    if path.is_dir():
        files = _list_trajectories(path, fmt)
        if not files:
            raise InputError(f"no <seq>.txt or <seq>.tum trajectory files in this {role} directory", path)
        return _Side(role, files, False, str(path))
    if path.is_file():
        return _Side(role, {path.stem: path}, True, str(path))
    raise InputError(f"{role}: no such file or directory", path)


def _select(gt: _Side, pred: _Side, seqs: Sequence[str] | None) -> list[tuple[str, Any, Any]]:
    """Pair the two sides: [(seq, gt item, pred item)] in order."""
    if seqs is not None:
        seqs = [str(s) for s in seqs]
        if not seqs:
            raise InputError("seqs is empty: name at least one sequence")
        if len(set(seqs)) != len(seqs):
            raise InputError(f"a sequence is named twice in seqs: {' '.join(seqs)}")
    if gt.single or pred.single:
        if seqs is not None and len(seqs) != 1:
            raise InputError(
                f"{'ground truth' if gt.single else 'prediction'} is a single file, so name one "
                f"sequence at most (got {len(seqs)}: {' '.join(seqs)})"
            )
        if gt.single and pred.single:
            seq = seqs[0] if seqs else next(iter(gt.items))
            return [(seq, next(iter(gt.items.values())), next(iter(pred.items.values())))]
        one, many = (gt, pred) if gt.single else (pred, gt)
        seq = seqs[0] if seqs else next(iter(one.items))
        if seq not in many.items:
            raise InputError(
                f"sequence {seq!r} (from {one.where}) has no {seq}.txt in {many.where} "
                f"(has: {_names(many)})"
            )
        pair = (next(iter(one.items.values())), many.items[seq])
        return [(seq, *(pair if gt.single else pair[::-1]))]
    if seqs is None:
        extra = [s for s in pred.items if s not in gt.items]
        if extra:
            extra.sort(key=_natural_key)
            raise InputError(
                f"{pred.where} has {', '.join(e + '.txt' for e in extra)} without ground truth in "
                f"{gt.where}; select the sequences to evaluate with --seqs (seqs=[...] in Python)"
            )
        seqs = sorted(pred.items, key=_natural_key)
    for side in (gt, pred):
        missing = [s for s in seqs if s not in side.items]
        if missing:
            raise InputError(
                f"requested sequence {', '.join(missing)} missing from {side.role} {side.where} "
                f"(has: {_names(side)})"
            )
    return [(s, gt.items[s], pred.items[s]) for s in seqs]


def _names(side: _Side, limit: int = 12) -> str:
    names = sorted(side.items, key=_natural_key)
    return " ".join(names[:limit]) + (" ..." if len(names) > limit else "")


def _times_file(times: str | os.PathLike | None, seq: str, single: bool) -> Path | None:
    """The times file of ``seq``: ``times`` itself if a file, else ``times/<seq>.txt`` or
    ``times/<seq>/times.txt`` (KITTI's ``sequences/<seq>/times.txt``)."""
    if times is None:
        return None
    t = Path(times)
    if t.is_file():
        if not single:
            raise InputError("a single times file fits a single sequence: give a directory of "
                             "<seq>.txt or <seq>/times.txt for several", t)
        return t
    if t.is_dir():
        for cand in (t / f"{seq}.txt", t / seq / "times.txt"):
            if cand.is_file():
                return cand
        raise InputError(f"no times file for sequence {seq!r} ({seq}.txt or {seq}/times.txt)", t)
    raise InputError("times: no such file or directory", t)


def _trajectory(item: Any, seq: str, role: str, fmt: str, times: Path | None) -> tuple[Trajectory, str]:
    """A validated Trajectory and a name for messages from a path, array or Trajectory."""
    if isinstance(item, str | os.PathLike):
        return read_trajectory(item, fmt, times), str(item)
    T, what = _poses(item, seq, role)
    stamps = item.timestamps if isinstance(item, Trajectory) else None
    if times is not None:
        stamps = read_times(times)
        if len(stamps) != len(T):
            raise InputError(f"times file has {len(stamps)} times for the {len(T)} poses of {what}", times)
    return Trajectory(T, stamps, None), what


def _poses(item: Any, seq: str, role: str) -> tuple[np.ndarray, str]:
    """(N, 4, 4) float64 poses and a name for messages from an array or Trajectory."""
    what = f"{role} sequence {seq!r}"
    try:
        T = as_poses(item.poses if isinstance(item, Trajectory) else item, "poses")
    except (TypeError, ValueError) as e:
        raise InputError(f"{what}: {e}") from None
    finite = np.isfinite(T).reshape(len(T), -1).all(1)
    if not finite.all():
        raise InputError(f"{what}: NaN or infinite value in pose {int(np.argmin(finite))}")
    bad = rotation_defects(T[:, :3, :3])[0]
    if bad.any():
        raise InputError(f"{what}: rotation of pose {int(np.argmax(bad))} is not orthonormal")
    return T, what


# ----------------------------------------------------------------------------- metrics


def _pair(
    G: Trajectory, P: Trajectory, g_name: str, p_name: str, max_diff: float, offset: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, str]:
    """Associated poses (K, 4, 4) of both sides, their (ground-truth) times (K,) or None, and how."""
    if G.timestamps is not None and P.timestamps is not None:
        ig, ip = associate(G.timestamps, P.timestamps, max_diff, offset)
        if len(ig) == 0:
            raise InputError(
                f"no timestamps of prediction {p_name} within {max_diff:g} s of ground truth {g_name} "
                f"(offset {offset:g} s; their ranges: {P.timestamps[0]:.3f}-{P.timestamps[-1]:.3f} s and "
                f"{G.timestamps[0]:.3f}-{G.timestamps[-1]:.3f} s); set the offset or the largest difference"
            )
        return G.poses[ig], P.poses[ip], G.timestamps[ig], "timestamps"
    if len(G) != len(P):
        raise InputError(
            f"pose counts differ: ground truth {g_name} has {len(G)} poses, prediction {p_name} has "
            f"{len(P)}; to associate them by time both need timestamps (TUM files, or times files for KITTI ones)"
        )
    stamps = G.timestamps if G.timestamps is not None else P.timestamps
    return G.poses, P.poses, stamps, "order"


def evaluate_sequence(
    gt: np.ndarray, pred: np.ndarray, align: str = "none", seq: str = "",
    rpe: RPESettings | None = None, times: np.ndarray | None = None,
) -> SequenceResult:
    """Re-base both, align the prediction, compute every metric of one sequence (N, 4, 4) each.

    The poses must already be paired (same N); ``times`` (N,) are kept for the plots."""
    gt, pred = as_poses(gt, "gt poses"), as_poses(pred, "pred poses")
    gt = affine_inverse(gt[:1]) @ gt  # re-base: T_i <- inv(T_0) @ T_i
    pred = align_poses(gt, affine_inverse(pred[:1]) @ pred, align)
    seg, other, errors = sequence_metrics(gt, pred, rpe, with_errors=True)
    row = {
        "t_rel": seg.t_rel,
        "r_rel": seg.r_rel,
        **{k: other[k] for k in ("ate", "rpe_t", "rpe_r", "scale_error")},
        "frames": len(gt),
        "length_m": float(path_distances(gt)[-1]),
        "rpe_pairs": other["rpe_pairs"],
        **{k: other[k] for k in STATS_METRICS},
    }
    return SequenceResult(seq, gt, pred, seg, row, errors, times)


def _mean(values: list[Any]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def summarise(results: Sequence[SequenceResult], protocol: str) -> dict[str, Any]:
    """The mean row over sequence results under ``protocol`` ('xvo' or 'devkit')."""
    rows = [r.metrics for r in results]
    mean: dict[str, Any] = {k: _mean([row[k] for row in rows]) for k in METRIC_KEYS}
    if protocol == "devkit":
        pooled = SegmentErrors.concat([r.segments for r in results])
        mean["t_rel"], mean["r_rel"] = pooled.t_rel, pooled.r_rel
    mean["frames"] = int(sum(row["frames"] for row in rows))
    mean["length_m"] = float(sum(row["length_m"] for row in rows))
    mean["rpe_pairs"] = int(sum(row["rpe_pairs"] for row in rows))
    for key in STATS_METRICS:
        mean[key] = {s: _mean([row[key][s] for row in rows]) for s in STAT_KEYS}
    return mean


def _non_finite(row: dict[str, Any], prefix: str = "") -> list[str]:
    """Keys of ``row`` (nested: ``ate_stats.rmse``) whose value is a NaN or infinite number."""
    bad = []
    for k, v in row.items():
        if isinstance(v, dict):
            bad += _non_finite(v, f"{prefix}{k}.")
        elif isinstance(v, float) and not math.isfinite(v):
            bad.append(f"{prefix}{k} = {v}")
    return bad


def _check_finite_metrics(row: dict[str, Any], *sides: tuple[np.ndarray, str]) -> None:
    """Finite poses can still overflow the metrics (positions of 1e300 m): refuse, naming the
    side with the larger positions, rather than write Infinity (not JSON) into metrics.json."""
    bad = _non_finite(row)
    if not bad:
        return
    size, name = max((float(np.abs(T[:, :3, 3]).max()), name) for T, name in sides)
    raise InputError(f"the metrics overflow ({', '.join(bad[:3])}): positions up to {size:.3g} m cannot be "
                     "evaluated; check the file's units and values", name)


def _check_choice(value: str, choices: tuple[str, ...], what: str) -> None:
    if value not in choices:
        raise InputError(f"unknown {what} {value!r} (expected one of: {', '.join(choices)})")


def _where(source: Source) -> str:
    return "mapping" if isinstance(source, Mapping) else str(source)


def evaluate_detailed(
    gt: Source,
    pred: Source,
    align: str = "none",
    protocol: str = "xvo",
    seqs: Sequence[str] | None = None,
    fmt: str = "auto",
    *,
    rpe: RPESettings | None = None,
    max_diff: float = MAX_DIFF_S,
    offset: float = 0.0,
    gt_times: str | os.PathLike | None = None,
    pred_times: str | os.PathLike | None = None,
    name: str = "prediction",
) -> Evaluation:
    """Like :func:`evaluate`, also keeping the trajectories and the errors (for plots)."""
    try:
        align = canonical_mode(align)
    except ValueError:
        _check_choice(align, ALIGN_MODES, "alignment")
    _check_choice(protocol, PROTOCOLS, "protocol")
    _check_choice(fmt, FORMATS, "format")
    if not max_diff >= 0:
        raise InputError(f"the largest timestamp difference must be >= 0 s, got {max_diff}")
    rpe = rpe or RPESettings()
    g_side, p_side = _side(gt, "ground truth", fmt), _side(pred, "prediction", fmt)
    pairs = _select(g_side, p_side, seqs)
    out = Evaluation(protocol, align, name=name)
    inputs: dict[str, Any] = {}
    single = len(pairs) == 1
    for seq, g_item, p_item in pairs:
        G, g_name = _trajectory(g_item, seq, "ground truth", fmt, _times_file(gt_times, seq, single))
        P, p_name = _trajectory(p_item, seq, "prediction", fmt, _times_file(pred_times, seq, single))
        g_poses, p_poses, stamps, how = _pair(G, P, g_name, p_name, max_diff, offset)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # an overflow is checked below
            out.sequences[seq] = evaluate_sequence(orthonormalize(g_poses), orthonormalize(p_poses), align, seq,
                                                   rpe, stamps)
        _check_finite_metrics(out.sequences[seq].metrics, (g_poses, g_name), (p_poses, p_name))
        inputs[seq] = {"gt": g_name, "pred": p_name, "gt_poses": len(G), "pred_poses": len(P),
                       "matched": len(g_poses), "associated_by": how}
    out.metrics = {
        "evaluator": {"name": "xvo", "version": __version__},
        "protocol": protocol,
        "align": align,
        "settings": {
            "protocol": protocol, "align": align, "format": fmt, "rpe": rpe.as_dict(),
            "association": {"max_diff_s": float(max_diff), "offset_s": float(offset)},
        },
        "inputs": {"name": name, "gt": _where(gt), "pred": _where(pred), "sequences": inputs},
        "sequences": {s: r.metrics for s, r in out.sequences.items()},
        "mean": summarise(list(out.sequences.values()), protocol),
    }
    return out


def evaluate(
    gt: Source,
    pred: Source,
    align: str = "none",
    protocol: str = "xvo",
    seqs: Sequence[str] | None = None,
    fmt: str = "auto",
    **options: Any,
) -> dict[str, Any]:
    """Evaluate predictions against ground truth; returns the metrics.json structure.

    ``gt``, ``pred``: a directory of ``<seq>.txt`` (or ``.tum``), a single file, or
    ``{seq: (N, 4, 4)}``. Without ``seqs`` the prediction's sequences are evaluated (each
    needs ground truth); with ``seqs`` exactly those (each must be on both sides). ``align``:
    none | scale-origin | scale-umeyama | se3 | sim3 | step-scale; ``protocol``: xvo | devkit;
    ``fmt``: auto | kitti | tum. Keyword options (see :func:`evaluate_detailed`): ``rpe``
    (:class:`xvo.eval.metrics.RPESettings`), ``max_diff`` and ``offset`` (s) of the timestamp
    association, ``gt_times`` / ``pred_times`` (times files for KITTI inputs), ``name``.
    Malformed input raises :class:`xvo.errors.InputError`.

    >>> import numpy as np
    >>> gt = np.tile(np.eye(4), (201, 1, 1)); gt[:, 2, 3] = np.arange(201.0)
    >>> m = evaluate({"a": gt}, {"a": gt})
    >>> m["sequences"]["a"]["t_rel"], m["mean"]["ate"], m["mean"]["frames"]
    (0.0, 0.0, 201)
    """
    return evaluate_detailed(gt, pred, align, protocol, seqs, fmt, **options).metrics


def method_names(preds: Sequence[Source], names: Sequence[str] | None = None) -> list[str]:
    """Names of the methods: ``names`` if given, else each prediction's file stem or folder name."""
    if names is not None:
        names = [str(n) for n in names]
        if len(names) != len(preds):
            raise InputError(f"{len(names)} names for {len(preds)} predictions: give one name per prediction")
    else:
        names = [f"method{i + 1}" if isinstance(p, Mapping) else (Path(p).stem if Path(p).is_file() else Path(p).name)
                 for i, p in enumerate(preds)]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"method name {', '.join(dup)} given twice: name the predictions apart (names=, or --names on the command line)")
    return names


def evaluate_methods(
    gt: Source, preds: Sequence[Source], names: Sequence[str] | None = None, **options: Any
) -> Comparison:
    """Evaluate several predictions against one ground truth with the same settings.

    ``options``: everything :func:`evaluate_detailed` takes. The metrics dict is
    ``{"evaluator", "settings", "methods": {name: <one method's metrics.json dict>}}``."""
    if not preds:
        raise InputError("no prediction to evaluate")
    labels = method_names(preds, names)
    methods = {n: evaluate_detailed(gt, p, name=n, **options) for n, p in zip(labels, preds, strict=True)}
    first = next(iter(methods.values())).metrics
    return Comparison(methods, {
        "evaluator": first["evaluator"],
        "settings": first["settings"],
        "methods": {n: e.metrics for n, e in methods.items()},
    })
