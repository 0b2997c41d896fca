"""Loading a checkpoint for a command, with every way it can be wrong as one clear error.

Used by the commands that run a model (``label``, ``export``, ``run``):

- weights without their ``.json`` sidecar: says the sidecar is missing (not "checkpoint not found");
- a sidecar that is binary, not JSON or not a JSON object: names the sidecar;
- weights holding NaN or infinite values: names the file and the first such tensor.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..model.checkpoint import check_finite_weights


def load_model_checked(path: str | Path | None, device: torch.device | str = "cpu") -> torch.nn.Module:
    """The model of checkpoint ``path`` (None: the shipped default model) on ``device`` in eval
    mode, after the checks above (:func:`xvo.model.checkpoint.read_sidecar` and ``load_weights``
    make them)."""
    from ..model import XVO

    return XVO.from_pretrained(path).to(device).eval()


__all__ = ["check_finite_weights", "load_model_checked"]
