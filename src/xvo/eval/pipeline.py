"""Evaluate predicted trajectories against ground truth: the engine behind ``xvo evaluate``.

Inputs are paths (a directory of ``<seq>.txt`` files, or a single trajectory file, KITTI
or TUM) or mappings ``{seq: (N, 4, 4) array}``. Per sequence, both trajectories are
re-based (frame 0 = identity), the prediction is aligned (``align``), then every metric of
:mod:`xvo.eval.metrics` is computed. The result has the structure of ``metrics.json``::

    {"protocol": "xvo", "align": "none",
     "sequences": {"00": {"t_rel": %, "r_rel": deg/100 m, "ate": m, "rpe_t": m, "rpe_r": deg,
                          "scale_error": unitless, "frames": N, "length_m": m}, ...},
     "mean": {...same keys...}}

Mean row: ``xvo`` protocol: t_rel, r_rel are means over the sequences that have segments;
``devkit`` protocol: they are the plain mean over all segments of all sequences (pooled).
In both, ate is the mean over sequences, rpe and scale error the mean over the sequences
where they are defined, frames and length_m are totals. Undefined values are ``None``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry import orthonormality_error
from ..trajectory import ORTHONORMAL_TOL, Trajectory, read_trajectory
from .align import ALIGN_MODES
from .align import align as align_poses
from .metrics import (
    SegmentErrors,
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
"""Keys of every row of metrics.json, in table order."""

Source = str | os.PathLike | Mapping[str, Any]


@dataclass
class SequenceResult:
    """One evaluated sequence: re-based ground truth and aligned prediction (N, 4, 4),
    its segment errors and its metrics row."""

    seq: str
    gt: np.ndarray
    pred: np.ndarray
    segments: SegmentErrors
    metrics: dict[str, Any]


@dataclass
class Evaluation:
    """Everything :func:`evaluate_detailed` computed; ``metrics`` is the metrics.json dict."""

    protocol: str
    align: str
    sequences: dict[str, SequenceResult] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)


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


def _side(source: Source, role: str) -> _Side:
    if isinstance(source, Mapping):
        if not source:
            raise InputError(f"{role}: empty mapping, no sequences")
        return _Side(role, {str(k): v for k, v in source.items()}, False, f"the {role} mapping")
    if isinstance(source, np.ndarray | Trajectory):
        raise InputError(f"{role}: pass a path or a mapping {{seq: poses}}, not a bare array")
    path = Path(source)
    if path.is_dir():
        files = {p.stem: p for p in path.iterdir() if p.suffix == ".txt" and p.is_file()}
        if not files:
            raise InputError(f"no <seq>.txt trajectory files in this {role} directory", path)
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


def _poses(item: Any, seq: str, role: str, fmt: str) -> tuple[np.ndarray, str]:
    """(N, 4, 4) float64 poses and a name for messages from a path, array or Trajectory."""
    if isinstance(item, str | os.PathLike):
        return read_trajectory(item, fmt).poses, str(item)
    what = f"{role} sequence {seq!r}"
    try:
        T = as_poses(item.poses if isinstance(item, Trajectory) else item, "poses")
    except (TypeError, ValueError) as e:
        raise InputError(f"{what}: {e}") from None
    finite = np.isfinite(T).reshape(len(T), -1).all(1)
    if not finite.all():
        raise InputError(f"{what}: NaN or infinite value in pose {int(np.argmin(finite))}")
    R = T[:, :3, :3]
    det = (R[:, 0] * np.cross(R[:, 1], R[:, 2])).sum(1)
    bad = (orthonormality_error(R) > ORTHONORMAL_TOL) | (det <= 0)
    if bad.any():
        raise InputError(f"{what}: rotation of pose {int(np.argmax(bad))} is not orthonormal")
    return T, what


# ----------------------------------------------------------------------------- metrics


def evaluate_sequence(gt: np.ndarray, pred: np.ndarray, align: str = "none", seq: str = "") -> SequenceResult:
    """Re-base both, align the prediction, compute every metric of one sequence (N, 4, 4) each."""
    gt, pred = as_poses(gt, "gt poses"), as_poses(pred, "pred poses")
    gt = affine_inverse(gt[:1]) @ gt  # re-base: T_i <- inv(T_0) @ T_i
    pred = align_poses(gt, affine_inverse(pred[:1]) @ pred, align)
    seg, other = sequence_metrics(gt, pred)
    row = {
        "t_rel": seg.t_rel,
        "r_rel": seg.r_rel,
        **other,
        "frames": len(gt),
        "length_m": float(path_distances(gt)[-1]),
    }
    return SequenceResult(seq, gt, pred, seg, row)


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
    return mean


def _check_choice(value: str, choices: tuple[str, ...], what: str) -> None:
    if value not in choices:
        raise InputError(f"unknown {what} {value!r} (expected one of: {', '.join(choices)})")


def evaluate_detailed(
    gt: Source,
    pred: Source,
    align: str = "none",
    protocol: str = "xvo",
    seqs: Sequence[str] | None = None,
    fmt: str = "auto",
) -> Evaluation:
    """Like :func:`evaluate`, also keeping the trajectories and segment errors (for plots)."""
    _check_choice(align, ALIGN_MODES, "alignment")
    _check_choice(protocol, PROTOCOLS, "protocol")
    _check_choice(fmt, FORMATS, "format")
    pairs = _select(_side(gt, "ground truth"), _side(pred, "prediction"), seqs)
    out = Evaluation(protocol, align)
    for seq, g_item, p_item in pairs:
        G, g_name = _poses(g_item, seq, "ground truth", fmt)
        P, p_name = _poses(p_item, seq, "prediction", fmt)
        if len(G) != len(P):
            raise InputError(
                f"pose counts differ: ground truth {g_name} has {len(G)} poses, "
                f"prediction {p_name} has {len(P)}"
            )
        out.sequences[seq] = evaluate_sequence(G, P, align, seq)
    out.metrics = {
        "protocol": protocol,
        "align": align,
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
) -> dict[str, Any]:
    """Evaluate predictions against ground truth; returns the metrics.json structure.

    ``gt``, ``pred``: a directory of ``<seq>.txt``, a single file, or ``{seq: (N, 4, 4)}``.
    Without ``seqs`` the prediction's sequences are evaluated (each needs ground truth);
    with ``seqs`` exactly those (each must be on both sides). ``align``: none | scale |
    se3 | sim3 | step-scale; ``protocol``: xvo | devkit; ``fmt``: auto | kitti | tum (TUM
    poses are associated by order). Malformed input raises :class:`xvo.errors.InputError`.

    >>> import numpy as np
    >>> gt = np.tile(np.eye(4), (201, 1, 1)); gt[:, 2, 3] = np.arange(201.0)
    >>> m = evaluate({"a": gt}, {"a": gt})
    >>> m["sequences"]["a"]["t_rel"], m["mean"]["ate"], m["mean"]["frames"]
    (0.0, 0.0, 201)
    """
    return evaluate_detailed(gt, pred, align, protocol, seqs, fmt).metrics
