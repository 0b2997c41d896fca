"""Validation during training: predict the validation sequences, evaluate them, keep the best model.

The score is t_rel (ATE where t_rel is undefined, on short drives), no alignment; the best model
so far is ``<out>/best.safetensors`` with its figures in ``best_score.json``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from ..errors import InputError
from ..fileio import read_json, write_text_atomic
from .config import SplitConfig

if TYPE_CHECKING:
    from ..model import PoseNetwork


def _best_score(path: Path) -> float | None:
    """The score of ``best_score.json`` (None: none yet); a damaged file is an error naming it."""
    if not path.is_file():
        return None
    rec = read_json(path, "best-score record", expect=dict)
    score = rec.get("score")
    if not (isinstance(score, int | float) and not isinstance(score, bool) and math.isfinite(score)):
        raise InputError(f"field 'score' must be a finite number, got {score!r} (remove the file to start over)", path)
    return float(score)


@torch.no_grad()
def validate(model: PoseNetwork, splits: list[SplitConfig], run: Path, epoch: int, logger: Any = None,
             step: int = 0) -> dict[str, Any]:
    """Predict every validation sequence, evaluate it against its ground truth (no alignment);
    ``logger.log(record, step)`` gets the mean figures."""
    from ..eval import evaluate
    from ..infer import predict_sequence
    from ..layout import list_sequences, read_sequence

    gt, pred = {}, {}
    for s in splits:
        for seq in s.seqs or list_sequences(s.root):
            info = read_sequence(s.root, seq)
            if info.poses is None:
                continue
            key = f"{Path(s.root).name}/{seq}" if len(splits) > 1 else seq
            gt[key] = info.poses
            pred[key] = predict_sequence(model, s.root, seq).poses
    if not gt:
        raise InputError("val: no validation sequence has ground-truth poses")
    res = evaluate(gt, pred, align="none", protocol="xvo")
    mean = res["mean"]
    rec = {"epoch": epoch, "step": step, **{f"val/{k}": v for k, v in mean.items() if isinstance(v, (int, float))}}
    if logger is not None:
        logger.log(rec, step)
    best_file = run / "best_score.json"
    t_rel = mean.get("t_rel")
    score = t_rel if t_rel is not None else mean.get("ate")
    best = _best_score(best_file)
    if score is not None and (best is None or score < best):
        model.save(run / "best.safetensors", training={"epoch": epoch, "step": step, "val": mean})
        write_text_atomic(best_file, json.dumps({"score": score, "epoch": epoch, "step": step, "val": mean}, indent=2))
    return res
