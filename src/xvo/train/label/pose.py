"""Pseudo-labelling (docs/method.md, "Cross-modal self-training", steps 2-3): run the teacher
on unlabelled video, keep the confident pairs.

Every pair (i, i+1) of every sequence gets the teacher's [R|t], its matrix-Fisher parameter
A and the entropy H of that distribution, written to ``<root>/pseudo/<seq>/labels.npz``
(:mod:`xvo.data.pseudo`). The filter marks which rows the student may use:

- ``entropy``: keep H < tau (the paper's tau_u = -5.668 nats, meaningful for rho = 1.025 and
  an accurate log-normaliser, see docs/fisher.md, "The threshold tau_u");
- ``fraction``: keep the most confident q of all pairs of the pool (a threshold that does not
  depend on rho or on how far the teacher trained);
- ``sigma-fraction``: keep the q of all pairs with the smallest translation sigma (a teacher
  with ``head.translation_sigma``): the matrix-Fisher entropy describes the rotation only, and
  a pseudo-label's translation error is what the student's metric scale learns from;
- ``consistency-fraction``: keep the q of all pairs whose forward prediction best agrees with
  the inverse of the teacher's prediction of the pair played backwards
  (:func:`xvo.geometry.forward_backward_disagreement`): a label-free check that still ranks the
  errors where the teacher meets a camera it never saw, where its own sigma is sure and wrong
  (docs/training.md, "Which pseudo-labels to keep").

The ranked rules keep their fraction of the whole pool, or with ``per_sequence`` of each
sequence: a score in metres (the disagreement, the sigma) is smallest on slow drives, so a
pool-wide cut keeps whole videos read slowly and drops whole fast ones, where the cut within
each video drops that video's worst pairs.

The teacher is identified by the SHA-256 of its weights file (:func:`teacher_fingerprint`), not
by its path: the same checkpoint under another path is the same teacher, and a checkpoint
replaced at the same path is another one. ``<root>/pseudo/teacher.json`` records it, and every
``labels.npz`` carries it too. A sequence already labelled by the same teacher is skipped, so an
interrupted run resumes; ``<root>/pseudo/summary.json`` records the rule, the threshold and what
was kept.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from ...errors import InputError
from ...fileio import read_json, write_json_atomic

if TYPE_CHECKING:
    from ...model import PoseNetwork


def teacher_fingerprint(weights: str | Path) -> str:
    """``sha256:<hex>`` of the teacher's weights file: what identifies a teacher."""
    from .weights import file_sha256

    return file_sha256(weights, "teacher's weights")


@dataclass
class LabelSummary:
    sequences: int
    pairs: int
    kept: int
    threshold: float
    rule: str

    @property
    def kept_fraction(self) -> float:
        return self.kept / self.pairs if self.pairs else 0.0


RULES = {"entropy": "entropy", "fraction": "entropy", "sigma-fraction": "translation_sigma",
         "consistency-fraction": "reversal_disagreement"}
"""Filter rules and the :class:`~xvo.data.pseudo.PseudoLabels` field each ranks the pairs by."""
Rule = Literal["entropy", "fraction", "sigma-fraction", "consistency-fraction"]


def _check_arguments(model: PoseNetwork, rule: str, tau: float, fraction: float, batch_size: int,
                     teacher_source: str) -> None:
    if rule not in RULES:
        raise InputError(f"unknown filter rule {rule!r} (one of {', '.join(RULES)})")
    if rule == "sigma-fraction" and not model.config.head.translation_sigma:
        raise InputError("filter rule sigma-fraction: the teacher has no translation sigma "
                         "(head.translation_sigma); use entropy or fraction", teacher_source or None)
    if rule != "entropy" and not 0.0 < fraction <= 1.0:
        raise InputError(f"keep fraction must lie in (0, 1], got {fraction}")
    if not math.isfinite(tau):
        raise InputError(f"tau must be a finite number of nats, got {tau}")
    if batch_size < 1:
        raise InputError(f"batch_size must be at least 1, got {batch_size}")


def pseudo_label(model: PoseNetwork, root: str | Path, seqs: list[str] | None = None, rule: Rule = "entropy",
                 tau: float | None = None, fraction: float = 0.3, batch_size: int = 8, teacher_id: str = "",
                 progress: bool = True, teacher_source: str = "", precision: str = "auto",
                 per_sequence: bool = False) -> LabelSummary:
    """Label every pair of ``root``'s sequences with ``model`` and apply the filter.

    ``teacher_id`` identifies the teacher (the CLI passes :func:`teacher_fingerprint`);
    ``teacher_source`` (its path) is recorded and named in errors about its outputs; ``precision``
    as :func:`xvo.model.runtime.resolve_precision`. The rule ``consistency-fraction`` also
    predicts every sequence played backwards (twice the cost). ``per_sequence``: a ranked rule
    keeps ``fraction`` of each sequence (module docstring)."""
    from tqdm import tqdm

    from ...data.pseudo import pseudo_path, read_pseudo_labels
    from ...fisher import TAU_U
    from ...layout import list_sequences, read_sequence

    root = Path(root)
    tau = TAU_U if tau is None else float(tau)
    _check_arguments(model, rule, tau, fraction, batch_size, teacher_source)
    names = seqs or list_sequences(root)
    for seq in names:
        read_sequence(root, seq)  # names and sequences checked before anything is written
    _claim_for_teacher(root, teacher_id, teacher_source)

    scores: dict[str, np.ndarray] = {}  # what the filter ranks (RULES)
    for seq in tqdm(names, unit="seq", desc="pseudo-label", disable=not progress):
        path = pseudo_path(root, seq)
        if path.is_file():
            labels = read_pseudo_labels(path)
            if labels.teacher and labels.teacher != teacher_id:
                raise InputError(f"labelled by another teacher ({labels.teacher}); remove {root / 'pseudo'} first", path)
        else:
            labels = _label_sequence(model, root, seq, tau, batch_size, precision, teacher_id, teacher_source,
                                     reversal=rule == "consistency-fraction")
        score = getattr(labels, RULES[rule])
        if score is None:
            raise InputError(f"labelled without the {RULES[rule].replace('_', ' ')} that rule {rule} ranks by; "
                             "remove the pseudo/ folder to label again", path)
        scores[seq] = score
    return _apply_filter(root, scores, rule, tau, fraction, teacher_id, per_sequence)


def _label_sequence(model: PoseNetwork, root: Path, seq: str, tau: float, batch_size: int, precision: str,
                    teacher_id: str, teacher_source: str, reversal: bool):
    """Predict one sequence's pairs (and with ``reversal`` the same pairs backwards), write its
    ``labels.npz`` with every pair kept below ``tau``; returns its labels."""
    from ...data.pseudo import PseudoLabels, save_pseudo_labels
    from ...geometry import pose_to_vector
    from ...infer import (
        checked_prediction,
        predict_sequence,
        reversed_pair_disagreement,
        sequence_frames,
    )

    pred = checked_prediction(lambda: predict_sequence(model, root, seq, batch_size=batch_size, precision=precision),
                              f"sequence {seq}", teacher_source or None, teacher_source or "the teacher")
    fb = None
    if reversal:
        fb = reversed_pair_disagreement(model, sequence_frames(root, seq)[0], pred.relative, batch_size, precision)
    n = len(pred.relative)
    labels = PseudoLabels(np.stack([np.arange(n), np.arange(1, n + 1)], 1), pose_to_vector(pred.relative, degrees=True),
                          pred.fisher.reshape(n, 9), pred.entropy, pred.entropy < tau, teacher_id,
                          pred.translation_sigma, fb)
    save_pseudo_labels(root, seq, labels)
    return labels


def _claim_for_teacher(root: Path, teacher_id: str, teacher_source: str) -> None:
    """Record the teacher in ``pseudo/teacher.json``, or refuse when another one labelled here."""
    marker = root / "pseudo" / "teacher.json"
    done_by = None
    if marker.is_file():
        done_by = read_json(marker, "pseudo-label teacher record", expect=dict).get("teacher")
        if not isinstance(done_by, str):
            raise InputError("field 'teacher' must be a string (remove the pseudo/ folder to start over)", marker)
    if done_by is not None and done_by != teacher_id:
        raise InputError(f"pseudo-labels of another teacher ({done_by}) are there; remove {root / 'pseudo'} first", marker)
    if done_by is None:
        write_json_atomic(marker, {"teacher": teacher_id, "source": teacher_source})


def _apply_filter(root: Path, scores: dict[str, np.ndarray], rule: str, tau: float, fraction: float,
                  teacher_id: str, per_sequence: bool = False) -> LabelSummary:
    """Set every sequence's ``keep`` flags by the rule (entropy below ``tau``, or the most confident
    ``fraction`` of all pairs by ``scores``, the rule's field of :data:`RULES`; of each sequence's
    pairs with ``per_sequence``) and write ``pseudo/summary.json`` (its threshold: the median of
    the sequences' own with ``per_sequence``)."""
    from ...data.pseudo import pseudo_path, read_pseudo_labels, save_pseudo_labels

    every = np.concatenate(list(scores.values())) if scores else np.zeros(0)
    if every.size == 0:
        raise InputError("no frame pairs to label", root)
    cuts: dict[str, float] = {}  # per sequence, with per_sequence
    if rule == "entropy":
        threshold = tau
    elif per_sequence:
        cuts = {seq: float(np.quantile(h, fraction, method="lower")) for seq, h in scores.items() if len(h)}
        threshold = float(np.median(list(cuts.values())))
    else:
        threshold = float(np.quantile(every, fraction, method="lower"))
    kept = 0
    for seq, h in scores.items():
        keep = h < tau if rule == "entropy" else h <= cuts.get(seq, threshold)
        kept += int(keep.sum())
        labels = read_pseudo_labels(pseudo_path(root, seq))
        if not np.array_equal(labels.keep, keep):
            save_pseudo_labels(root, seq, dataclasses.replace(labels, keep=keep, teacher=labels.teacher or teacher_id))
    summary = LabelSummary(len(scores), int(every.size), kept, threshold, rule)
    key = f"{RULES[rule]}_quantiles"
    write_json_atomic(root / "pseudo" / "summary.json", {
        "teacher": teacher_id, "rule": rule, "threshold": threshold,
        "per_sequence": bool(per_sequence and rule != "entropy"), "sequences": summary.sequences,
        "pairs": summary.pairs, "kept": kept, "kept_fraction": summary.kept_fraction,
        key: {str(q): float(np.quantile(every, q)) for q in (0.05, 0.25, 0.5, 0.75, 0.95)},
    })
    return summary
