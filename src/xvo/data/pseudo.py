"""Pseudo-label files: ``<root>/pseudo/<seq>/labels.npz`` (written by pseudo-labelling).

One NumPy archive per sequence with P pairs:

==========  ========  =====================================================================
key         shape     meaning
==========  ========  =====================================================================
pairs       (P, 2)    int64 frame indices (i, j) of the pair (j > i)
pose        (P, 6)    float, the teacher's relative pose inv(T_i) T_j as
                      (tx, ty, tz) metres and Euler (x, y, z) degrees, R = Rz Ry Rx
                      (:func:`xvo.geometry.pose_to_vector`)
fisher      (P, 9)    float, matrix-Fisher parameter A, row-major
entropy     (P,)      float, entropy of the rotation distribution (nats, relative to uniform)
sigma_t     (P,)      optional float, the teacher's translation sigma (metres; a teacher with
                      ``head.translation_sigma``)
fb_t        (P,)      optional float, metres between the teacher's translation and that of its
                      inverted prediction of the pair played backwards
                      (:func:`xvo.geometry.forward_backward_disagreement`)
keep        (P,)      optional bool, the filter's decision (absent: all kept)
teacher     ()        optional str, the teacher's fingerprint (``sha256:<hex>`` of its weights)
==========  ========  =====================================================================

Written atomically; readers validate keys, shapes and finiteness and name the file; a truncated
or foreign file is an :class:`~xvo.errors.InputError`, never a traceback.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..fileio import atomic_path
from ..layout import SequencePaths

PSEUDO_FILE = "labels.npz"
_SHAPES = {"pairs": 2, "pose": 6, "fisher": 9}
SCORES = ("sigma_t", "fb_t")
"""The optional per-pair uncertainties a filter may rank by, besides the entropy."""


@dataclass
class PseudoLabels:
    """The pseudo-labels of one sequence (shapes as in the module docstring)."""

    pairs: np.ndarray
    pose: np.ndarray
    fisher: np.ndarray
    entropy: np.ndarray
    keep: np.ndarray
    teacher: str = ""
    translation_sigma: np.ndarray | None = None
    reversal_disagreement: np.ndarray | None = None

    @property
    def scores(self) -> dict[str, np.ndarray]:
        """The optional per-pair scores that are present, by archive key (:data:`SCORES`)."""
        present = {"sigma_t": self.translation_sigma, "fb_t": self.reversal_disagreement}
        return {k: v for k, v in present.items() if v is not None}

    def lookup(self) -> dict[tuple[int, int], int]:
        """(i, j) -> row, for the kept rows."""
        return {(int(i), int(j)): r for r, (i, j) in enumerate(self.pairs) if self.keep[r]}


def pseudo_path(root: str | Path, seq: str) -> Path:
    return SequencePaths(Path(root), seq).pseudo_dir / PSEUDO_FILE


def write_pseudo_labels(root: str | Path, seq: str, pairs: np.ndarray, pose: np.ndarray, fisher: np.ndarray,
                        entropy: np.ndarray, keep: np.ndarray | None = None, teacher: str = "",
                        translation_sigma: np.ndarray | None = None,
                        reversal_disagreement: np.ndarray | None = None) -> Path:
    """Write ``pseudo/<seq>/labels.npz`` atomically; returns its path."""
    arrays = {
        "pairs": np.asarray(pairs, np.int64).reshape(-1, 2),
        "pose": np.asarray(pose, np.float64).reshape(-1, 6),
        "fisher": np.asarray(fisher, np.float64).reshape(-1, 9),
        "entropy": np.asarray(entropy, np.float64).reshape(-1),
    }
    if keep is not None:
        arrays["keep"] = np.asarray(keep, bool).reshape(-1)
    for key, score in (("sigma_t", translation_sigma), ("fb_t", reversal_disagreement)):
        if score is not None:
            arrays[key] = np.asarray(score, np.float64).reshape(-1)
    n = {len(a) for a in arrays.values()}
    if len(n) != 1:
        raise ValueError(f"pseudo-label arrays differ in length: { {k: len(a) for k, a in arrays.items()} }")
    path = pseudo_path(root, seq)
    extra = {"teacher": np.array(str(teacher))} if teacher else {}
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays, **extra)
    return path


def save_pseudo_labels(root: str | Path, seq: str, labels: PseudoLabels) -> Path:
    """:func:`write_pseudo_labels` of every field of ``labels``."""
    return write_pseudo_labels(root, seq, labels.pairs, labels.pose, labels.fisher, labels.entropy, keep=labels.keep,
                               teacher=labels.teacher, translation_sigma=labels.translation_sigma,
                               reversal_disagreement=labels.reversal_disagreement)


def read_pseudo_labels(path: str | Path) -> PseudoLabels:
    """Read and validate a ``labels.npz``; raises :class:`InputError` naming the file."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        reason = "empty file" if isinstance(e, EOFError) else str(e) or type(e).__name__
        raise InputError(f"unreadable pseudo-label archive ({reason}); remove it to label the sequence again", path) from None
    missing = [k for k in ("pairs", "pose", "fisher", "entropy") if k not in data]
    if missing:
        raise InputError(f"pseudo-label archive lacks {missing} (expected keys pairs, pose, fisher, entropy[, keep])", path)
    for key in ("pairs", "pose", "fisher", "entropy", "keep", *SCORES):
        if key in data and data[key].dtype.kind not in "iufb":
            raise InputError(f"'{key}' must hold numbers, got dtype {data[key].dtype}", path)
    P = data["pairs"].shape[0] if data["pairs"].ndim == 2 else -1
    for key, width in _SHAPES.items():
        if data[key].shape != (P, width):
            raise InputError(f"'{key}' must have shape (P, {width}), got {data[key].shape}", path)
    for key in ("entropy", *SCORES):
        if key in data and data[key].shape != (P,):
            raise InputError(f"'{key}' must have shape ({P},), got {data[key].shape}", path)
    keep = data.get("keep", np.ones(P, bool)).astype(bool)
    if keep.shape != (P,):
        raise InputError(f"'keep' must have shape ({P},), got {keep.shape}", path)
    for key in ("pose", "fisher", "entropy", *SCORES):
        if key in data and not np.isfinite(data[key]).all():
            raise InputError(f"'{key}' holds NaN or infinite values", path)
    if "sigma_t" in data and (data["sigma_t"] <= 0).any():
        raise InputError("'sigma_t' must be positive metres", path)
    if "fb_t" in data and (data["fb_t"] < 0).any():
        raise InputError("'fb_t' must be non-negative metres", path)
    teacher = data.get("teacher")
    if teacher is not None and (teacher.shape != () or teacher.dtype.kind != "U"):
        raise InputError(f"'teacher' must be one string, got {teacher.dtype} {teacher.shape}", path)
    pairs = data["pairs"].astype(np.int64)
    if (pairs[:, 1] <= pairs[:, 0]).any() or (pairs < 0).any():
        raise InputError("'pairs' must hold frame indices (i, j) with 0 <= i < j", path)
    sigma, fb = (data[k].astype(np.float64) if k in data else None for k in SCORES)
    return PseudoLabels(pairs, data["pose"].astype(np.float64), data["fisher"].astype(np.float64),
                        data["entropy"].astype(np.float64), keep, "" if teacher is None else str(teacher), sigma, fb)
