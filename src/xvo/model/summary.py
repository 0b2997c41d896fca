"""Parameter counts per part and tensor shapes after each stage (``xvo model summary``)."""

from __future__ import annotations

from typing import Any

import torch

from .config import ModelConfig
from .network import build_model


def _shape(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return list(x.shape)
    if isinstance(x, (list, tuple)):
        return [_shape(v) for v in x]
    return None


def model_summary(config: ModelConfig, batch: int = 1) -> dict[str, Any]:
    """``{"config", "parameters": {part: count}, "shapes": [(stage, shape), ...]}`` from one no-grad forward."""
    model = build_model(config).eval()
    stages: list[tuple[str, Any]] = []
    hooks = []
    seen: set[str] = set()

    def record(name: str, pick=lambda out: out):
        def hook(_mod, _inp, out):
            if name not in seen:  # shared modules (pyramids) run once per frame
                seen.add(name)
                stages.append((name, _shape(pick(out))))
        return hook

    enc = model.encoder
    for i, level in enumerate(enc.stage1.pyramid.levels):
        hooks.append(level.register_forward_hook(record(f"encoder.stage1.pyramid.level{i + 1}")))
    hooks.append(enc.stage1.register_forward_hook(record("encoder.stage1.flow (1/4)", lambda o: o[2])))
    if enc.stages == 2:
        for i, level in enumerate(enc.stage2.pyramid.levels):
            hooks.append(level.register_forward_hook(record(f"encoder.stage2.pyramid.level{i + 1}")))
    hooks.append(enc.register_forward_hook(record("encoder (output)")))
    if hasattr(model.transformer, "embed"):  # the ViT; the conv token encoder has no patch embedding
        hooks.append(model.transformer.embed.register_forward_hook(record("transformer.patch_embed")))
    hooks.append(model.transformer.register_forward_hook(record("transformer (tokens)")))
    hooks.append(model.head.register_forward_hook(record("head.pose / head.fisher", lambda o: o[:2])))
    for task, dec in model.decoders.items():
        hooks.append(dec.register_forward_hook(record(f"decoder.{task}")))
    h, w = config.input_size
    x = torch.zeros(batch, 6, h, w)
    with torch.no_grad():
        model(x)
    for hk in hooks:
        hk.remove()
    return {"config": config.name, "aux": list(config.aux), "input": [batch, 6, h, w],
            "parameters": model.parameter_counts(), "shapes": stages}


def format_summary(s: dict[str, Any]) -> str:
    lines = [f"XVO model '{s['config']}' aux={','.join(s['aux']) or '(teacher)'} input {tuple(s['input'])}", "",
             f"{'part':<24}{'parameters':>14}"]
    for k, v in s["parameters"].items():
        lines.append(f"{k:<24}{v:>14,}  ({v / 1e6:.2f} M)")
    lines += ["", f"{'stage':<44}shape"]
    for name, shape in s["shapes"]:
        lines.append(f"{name:<44}{shape}")
    return "\n".join(lines)


__all__ = ["format_summary", "model_summary"]
