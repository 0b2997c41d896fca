"""Checkpoints: ``<name>.safetensors`` (weights) + ``<name>.json`` (model config, provenance).

Nothing is ever downloaded: a missing file is a :class:`~xvo.errors.MissingFileError` saying
how to get weights. A checkpoint that does not fit the model (other configuration, other
tensors) is an :class:`~xvo.errors.InputError` listing the differences; there is no silent
partial load.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
from pathlib import Path
from typing import Any

import torch

from .. import __version__
from ..errors import InputError, MissingFileError
from ..fileio import atomic_path, read_json, write_json_atomic

FORMAT = "xvo-checkpoint/1"
HOW_TO_GET = ("train one with `xvo train` (the teacher needs only labelled data) or download the "
              "authors' released checkpoint and convert it with `xvo import xvo-official`; xvo never downloads "
              "weights at run time")


def checkpoint_paths(path: str | Path) -> tuple[Path, Path]:
    """(weights, sidecar) for a ``.safetensors`` path, its ``.json``, a stem, or a folder with ``model.*``."""
    p = Path(path)
    if p.is_dir():
        p = p / "model.safetensors"
    if p.suffix == ".json":
        p = p.with_suffix(".safetensors")
    elif p.suffix != ".safetensors":
        p = p.with_name(p.name + ".safetensors")
    return p, p.with_suffix(".json")


def save_model(model: torch.nn.Module, path: str | Path, training: dict[str, Any] | None = None) -> Path:
    """Write weights and sidecar atomically (sidecar last, so a complete pair marks a finished save)."""
    from safetensors.torch import save_file

    weights, sidecar = checkpoint_paths(path)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    meta = {
        "format": FORMAT,
        "config": dataclasses.asdict(model.config),
        "provenance": {
            "xvo_version": __version__,
            "torch_version": torch.__version__,
            "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "parameters": sum(v.numel() for v in state.values()),
        },
        "training": training or {},
    }
    with atomic_path(weights) as tmp:
        save_file(state, str(tmp), metadata={"format": FORMAT})
    write_json_atomic(sidecar, meta)
    return weights


def read_sidecar(path: str | Path) -> dict[str, Any]:
    """The sidecar (``.json``) of checkpoint ``path``, checked to be an xvo sidecar."""
    weights, sidecar = checkpoint_paths(path)
    if not weights.is_file():
        raise MissingFileError(f"{weights}: checkpoint file not found; {HOW_TO_GET}")
    if not sidecar.is_file():  # the weights alone cannot be used: the sidecar holds the model configuration
        raise MissingFileError(f"{sidecar}: the checkpoint's sidecar (model configuration) is missing although the "
                               f"weights {weights.name} are there; copy the .json written beside them too")
    meta = read_json(sidecar, "checkpoint sidecar (.json)", expect=dict)
    if meta.get("format") != FORMAT or "config" not in meta:
        raise InputError(f"not an xvo checkpoint sidecar (expected format {FORMAT!r} and a 'config')", sidecar)
    return meta


def config_diff(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted keys where two nested config dicts differ, e.g. ``['aux', 'input_size']``."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_diff(va, vb, f"{prefix}{k}.")
        elif _norm(va) != _norm(vb):
            out.append(f"{prefix}{k}")
    return out


def _norm(v: Any) -> Any:
    return [_norm(x) for x in v] if isinstance(v, (list, tuple)) else v


def load_weights(model: torch.nn.Module, path: str | Path, map_location: str | torch.device = "cpu",
                 allow_missing: tuple[str, ...] = ()) -> dict[str, Any]:
    """Load the weights at ``path`` into ``model`` (strict). Returns the sidecar.

    ``allow_missing``: state-dict prefixes the checkpoint may lack (e.g. ``("decoders.",)`` to
    start a student from a teacher); everything else must match in name and shape.
    """
    meta, state, weights = _read_checkpoint(path, map_location)
    own = model.state_dict()
    allowed = tuple(allow_missing)
    missing = [k for k in own if k not in state and not (allowed and k.startswith(allowed))]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}"
              for k in own if k in state and state[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        keys = config_diff(meta["config"], dataclasses.asdict(model.config)) if hasattr(model, "config") else []
        parts = []
        if keys:
            parts.append(f"config keys that differ: {', '.join(keys)}")
        for name, items in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", shapes)):
            if items:
                more = f" (+{len(items) - 8} more)" if len(items) > 8 else ""
                parts.append(f"{len(items)} {name}: {', '.join(items[:8])}{more}")
        raise InputError("checkpoint does not fit this model: " + "; ".join(parts), weights)
    model.load_state_dict(state, strict=not allow_missing)
    return meta


def _read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu"
                     ) -> tuple[dict[str, Any], dict[str, torch.Tensor], Path]:
    """(sidecar, state dict, weights path) of checkpoint ``path``, its weights checked to be finite."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    meta = read_sidecar(path)
    weights, _ = checkpoint_paths(path)
    try:
        state = load_file(str(weights), device=str(map_location))
    except (SafetensorError, OSError) as e:
        raise InputError(f"cannot read safetensors weights: {e}", weights) from None
    check_finite_weights(state, weights)
    return meta, state, weights


def check_finite_weights(state: dict[str, torch.Tensor] | torch.nn.Module, weights: str | Path) -> None:
    """:class:`InputError` naming ``weights`` when a tensor of ``state`` (a state dict or a model)
    holds NaN or infinity: such a model predicts NaN, which fails far from its cause."""
    if isinstance(state, torch.nn.Module):
        state = state.state_dict()
    bad = [name for name, t in state.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        more = f" (+{len(bad) - 3} more)" if len(bad) > 3 else ""
        raise InputError(f"the weights hold NaN or infinite values in {', '.join(bad[:3])}{more}; "
                         "this checkpoint cannot be used (retrain, or take an earlier checkpoint)", weights)


def _check_replaceable(weights: Path, sidecar: Path) -> None:
    """Refuse to replace files that are not an xvo checkpoint (a foreign ``results.json`` beside
    ``results.safetensors``, weights without their sidecar): a writer never replaces what it did not write."""
    import json

    if not (weights.exists() or sidecar.exists()):
        return
    try:
        ours = json.loads(sidecar.read_text()).get("format") == FORMAT if sidecar.is_file() else False
    except (OSError, UnicodeDecodeError, ValueError, AttributeError):
        ours = False
    if not ours:
        taken = sidecar if sidecar.exists() else weights
        raise InputError("a file that is not an xvo checkpoint is in the way of the output; choose another --out "
                         "or pass --force to replace it", taken)


def average_checkpoints(paths: list[str | Path], out: str | Path, force: bool = False) -> Path:
    """Write the uniform average of the weights of ``paths`` to ``out`` (a "model soup").

    Fine-tunes of one start land in one basin of the loss, and their average is usually better
    than each of them (Wortsman et al., "Model soups", ICML 2022); checkpoints along one run at a
    low learning rate average the same way (stochastic weight averaging). The checkpoints must
    share one model configuration and the same tensors; floating-point tensors (BatchNorm running
    statistics included) are averaged in float64 and stored in their own dtype, integer tensors
    (BatchNorm's batch counters) are taken from the first. The sidecar keeps the first's
    configuration and lists every source with its training record. Returns the weights path.
    An earlier xvo checkpoint at ``out`` is replaced; any other file there only with ``force``.

    >>> average_checkpoints(["runs/a/model.safetensors", "runs/b"], "soup.safetensors")  # doctest: +SKIP
    """
    from safetensors.torch import save_file

    if len(paths) < 2:
        raise InputError(f"averaging needs at least two checkpoints, got {len(paths)}")
    out_weights, out_sidecar = checkpoint_paths(out)
    if out_weights.resolve() in {checkpoint_paths(p)[0].resolve() for p in paths}:
        raise InputError("the output would overwrite one of the averaged checkpoints", out_weights)
    if not force:
        _check_replaceable(out_weights, out_sidecar)
    metas, states, files = [], [], []
    for path in paths:
        meta, state, weights = _read_checkpoint(path)
        if metas:
            keys = config_diff(metas[0]["config"], meta["config"])
            if keys:
                raise InputError(f"other model configuration than {files[0]} (keys {', '.join(keys)}); only "
                                 "checkpoints of one configuration can be averaged", weights)
            if set(state) != set(states[0]) or any(state[k].shape != states[0][k].shape for k in state):
                raise InputError(f"other tensors than {files[0]}; only checkpoints of one model can be averaged",
                                 weights)
        metas.append(meta)
        states.append(state)
        files.append(weights)
    soup = {}
    for name, first in states[0].items():
        if first.is_floating_point():
            soup[name] = (sum(s[name].double() for s in states) / len(states)).to(first.dtype).contiguous()
        else:
            soup[name] = first
    out_weights.parent.mkdir(parents=True, exist_ok=True)
    meta = {**metas[0], "training": {"averaged_from": [{"weights": str(f), "training": m.get("training", {})}
                                                        for f, m in zip(files, metas, strict=True)]}}
    meta["provenance"] = {**metas[0].get("provenance", {}), "xvo_version": __version__,
                          "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    with atomic_path(out_weights) as tmp:
        save_file(soup, str(tmp), metadata={"format": FORMAT})
    write_json_atomic(out_sidecar, meta)
    return out_weights


__all__ = ["average_checkpoints", "check_finite_weights", "checkpoint_paths", "config_diff", "load_weights",
           "read_sidecar", "save_model"]
