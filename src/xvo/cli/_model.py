"""Loading a checkpoint for a command, with every way it can be wrong as one clear error.

Used by the commands that run a model (``label``, ``export``; ``run`` can use it too):

- weights without their ``.json`` sidecar: says the sidecar is missing (not "checkpoint not found");
- a sidecar that is binary, not JSON or not a JSON object: names the sidecar;
- weights holding NaN or infinite values: names the file and the first such tensor.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..errors import InputError, MissingFileError


def load_model_checked(path: str | Path, device: torch.device | str = "cpu") -> torch.nn.Module:
    """The model of checkpoint ``path`` on ``device`` in eval mode, after the checks above."""
    from ..fileio import read_json
    from ..model import XVO
    from ..model.checkpoint import checkpoint_paths

    weights, sidecar = checkpoint_paths(path)
    if weights.is_file() and not sidecar.is_file():
        raise MissingFileError(f"{sidecar}: the checkpoint's sidecar (model configuration) is missing although the "
                               f"weights {weights.name} are there; copy the .json written beside them too")
    if sidecar.is_file():
        read_json(sidecar, "checkpoint sidecar (.json)", expect=dict)
    model = XVO.from_pretrained(path)
    check_finite_weights(model, weights)
    return model.to(device).eval()


def check_finite_weights(model: torch.nn.Module, weights: str | Path) -> None:
    """:class:`InputError` naming ``weights`` when a parameter or buffer holds NaN or infinity."""
    bad = [name for name, t in model.state_dict().items()
           if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        more = f" (+{len(bad) - 3} more)" if len(bad) > 3 else ""
        raise InputError(f"the weights hold NaN or infinite values in {', '.join(bad[:3])}{more}; "
                         "this checkpoint cannot be used (retrain, or take an earlier checkpoint)", weights)
