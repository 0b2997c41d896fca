"""Importing the authors' released files: XVO training checkpoints and MaskFlownet weights.

The released model is this package's ``released`` preset (``paper`` with
``encoder.variant: maskflownet`` and the ViT's LayerNorm epsilon 1e-6): with the weights
renamed by :func:`released_name_map` it computes the released network's function. The map
is the whole contract: every released tensor has one name of ours, or is left out for a reason
in :data:`LEFT_OUT`; anything else, a missing tensor or a shape that differs is an error that
lists them. docs/model.md ("Released checkpoints") has the table.

>>> names = released_name_map()
>>> names["encoder.maskflownet.MaskFlownet_S.deform5.weight"]
'encoder.stage1.warps.0.conv.weight'
>>> names["decoder.rot.weight"]
'head.fisher.weight'
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..errors import InputError
from .config import ModelConfig, model_config
from .safeload import load_checkpoint, plain_state_dict

STAGE1 = "encoder.maskflownet.MaskFlownet_S."
STAGE2 = "encoder.maskflownet."
PRESET = "released"

LEFT_OUT: list[tuple[str, str]] = [
    (r"^encoder\.maskflownet\.(conv2_[0-4]|pred_flow2|dc_conv[1-7])\.",
     "stage 2's 1/4 estimator and context network: the released forward stops at 1/4 before them"),
    (r"^(mask|flow|depth)_decoder\.",
     "training-only auxiliary decoder (BatchNorm transposed-conv stack): xvo's dense decoders are another design"),
    (r"^audio_(adapter|decoder)\.",
     "training-only audio decoder (the 180 M-parameter Linear adapter and a-unet UNet): no counterpart in xvo's lean one"),
]
"""(regex on the released name, why it is not imported). Pose and uncertainty use none of them."""


def _pair(m: dict[str, str], src: str, dst: str) -> None:
    for p in ("weight", "bias"):
        m[f"{src}.{p}"] = f"{dst}.{p}"


def released_name_map(depth: int = 4) -> dict[str, str]:
    """Every imported released tensor name -> its name in :class:`~xvo.model.XVO` (``released``).

    Levels: the released code names modules by pyramid level l (6 = 1/64 ... 2 = 1/4); ours
    index them coarse to fine from 0 (``estimators.{6 - l}``, ``upfeats.{5 - l}`` for the
    deconvolution into level l, ``warps.{5 - l}``, ``stage2.deforms.{6 - l}``)."""
    m: dict[str, str] = {}
    for src, dst, names in ((STAGE1, "encoder.stage1.", "abc"), (STAGE2, "encoder.stage2.", "xyz")):
        for level in range(1, 7):
            for s, n in enumerate(names):
                _pair(m, f"{src}conv{level}{n}.0", f"{dst}pyramid.levels.{level - 1}.{s}.0")
    for i, level in enumerate(range(6, 1, -1)):  # stage 1: every level runs
        for j in range(5):
            _pair(m, f"{STAGE1}conv{level}_{j}.0", f"encoder.stage1.estimators.{i}.convs.{j}.0")
        _pair(m, f"{STAGE1}pred_flow{level}", f"encoder.stage1.estimators.{i}.flow")
        if level > 2:
            _pair(m, f"{STAGE1}pred_mask{level}", f"encoder.stage1.estimators.{i}.mask")
            _pair(m, f"{STAGE1}upfeat{level - 1}", f"encoder.stage1.upfeats.{i}.deconv")
        if level < 6:
            _pair(m, f"{STAGE1}deform{level}", f"encoder.stage1.warps.{5 - level}.conv")
            _pair(m, f"{STAGE1}conv{level}f.0", f"encoder.stage1.warps.{5 - level}.tradeoff")
    for k in range(1, 7):
        _pair(m, f"{STAGE1}dc_conv{k}.0", f"encoder.stage1.context.{k - 1}.0")
    _pair(m, f"{STAGE1}dc_conv7", "encoder.stage1.context.6")
    for i, level in enumerate(range(6, 2, -1)):  # stage 2: levels 6 ... 3 estimate, 2 is the cut
        for j in range(5):
            _pair(m, f"{STAGE2}conv{level}_{j}.0", f"encoder.stage2.estimators.{i}.convs.{j}.0")
        _pair(m, f"{STAGE2}pred_flow{level}", f"encoder.stage2.estimators.{i}.flow")
        _pair(m, f"{STAGE2}upfeat{level - 1}", f"encoder.stage2.upfeats.{i}.deconv")
    for i, level in enumerate(range(6, 1, -1)):
        _pair(m, f"{STAGE2}deform{level}", f"encoder.stage2.deforms.{i}")
    m["transformer.pos_embed"] = "transformer.pos"
    _pair(m, "transformer.patch_embed.proj", "transformer.embed")
    for b in range(depth):
        src = dst = f"transformer.blocks.{b}."
        for name in ("norm1", "attn.qkv", "attn.proj", "norm2"):
            _pair(m, src + name, dst + name)
        _pair(m, src + "mlp.fc1", dst + "mlp.0")
        _pair(m, src + "mlp.fc2", dst + "mlp.3")
    _pair(m, "transformer.norm", "transformer.norm")
    for src, dst in (("fc1", "mlp.1"), ("fc2", "mlp.3"), ("fc3", "pose"), ("rot", "fisher")):
        _pair(m, f"decoder.{src}", f"head.{dst}")
    return m


def left_out_reason(name: str) -> str | None:
    """Why the released tensor ``name`` is not imported, or None if it should be."""
    for pattern, reason in LEFT_OUT:
        if re.search(pattern, name):
            return reason
    return None


@dataclass
class ImportReport:
    """What an import did: counts, and what was left out (reason -> tensor names)."""

    tensors: int = 0
    parameters: int = 0
    left_out: dict[str, list[str]] = field(default_factory=dict)
    left_out_parameters: int = 0
    skipped_unknown: list[str] = field(default_factory=list)
    epoch: Any = None

    def summary(self) -> str:
        """One line per fact: imported, then each reason for leaving tensors out."""
        lines = [f"imported {self.tensors} tensors ({self.parameters / 1e6:.2f} M parameters)"]
        if self.epoch is not None:
            lines[0] += f" from epoch {self.epoch}"
        for reason, names in self.left_out.items():
            lines.append(f"left out {len(names)} tensors: {reason}")
        if self.skipped_unknown:
            more = " ..." if len(self.skipped_unknown) > 5 else ""
            lines.append(f"skipped {len(self.skipped_unknown)} tensors with no counterpart: "
                         f"{', '.join(self.skipped_unknown[:5])}{more}")
        return "\n".join(lines)


def convert_state(state: dict[str, torch.Tensor], names: dict[str, str], own: dict[str, torch.Tensor],
                  where: str | Path, strict_unknown: bool = True) -> tuple[dict[str, torch.Tensor], ImportReport]:
    """Rename ``state`` by ``names`` and check it against ``own`` (our state dict).

    Every name of ``names`` must be in ``state`` with the shape of its target in ``own``; a
    tensor of ``state`` neither mapped nor in :data:`LEFT_OUT` is an error (``strict_unknown``)
    or skipped and reported."""
    report = ImportReport()
    out: dict[str, torch.Tensor] = {}
    missing, shapes, unknown = [], [], []
    for src, dst in names.items():
        if src not in state:
            missing.append(src)
            continue
        t = state[src]
        if tuple(t.shape) != tuple(own[dst].shape):
            shapes.append(f"{src} {tuple(t.shape)} (xvo {dst} needs {tuple(own[dst].shape)})")
            continue
        out[dst] = t.detach().to(own[dst].dtype).contiguous()
    for src, t in state.items():
        if src in names:
            continue
        reason = left_out_reason(src)
        if reason is None:
            unknown.append(src)
        else:
            report.left_out.setdefault(reason, []).append(src)
            report.left_out_parameters += t.numel()
    problems = []
    for what, items in (("missing", missing), ("with another shape", shapes),
                        ("unknown", unknown if strict_unknown else [])):
        if items:
            more = f" (+{len(items) - 8} more)" if len(items) > 8 else ""
            problems.append(f"{len(items)} tensors {what}: {', '.join(items[:8])}{more}")
    if problems:
        raise InputError("does not hold the released XVO network: " + "; ".join(problems), where)
    report.skipped_unknown = [] if strict_unknown else unknown
    report.tensors = len(out)
    report.parameters = sum(t.numel() for t in out.values())
    return out, report


def released_config(euler_unit: str = "deg") -> ModelConfig:
    """The ``released`` preset with the Euler unit the checkpoint was trained in."""
    return dataclasses.replace(model_config(PRESET), euler_unit=euler_unit)


def import_xvo_checkpoint(path: str | Path, out: str | Path, euler_unit: str = "deg") -> tuple[Path, ImportReport]:
    """``xvo import xvo-official``: a released training checkpoint (teacher or student) ->
    ``out`` (.safetensors + .json) for :func:`xvo.model.load_model`."""
    from .checkpoint import check_finite_weights
    from .network import build_model

    raw = load_checkpoint(path)
    state = plain_state_dict(raw, path)
    model = build_model(released_config(euler_unit))
    own = model.state_dict()
    ours, report = convert_state(state, released_name_map(model.config.transformer.depth), own, path)
    report.epoch = raw.get("epoch") if isinstance(raw, dict) else None
    check_finite_weights(ours, path)
    # pose_mean 0 / pose_std 1: the released head regresses raw numbers
    model.load_state_dict({**own, **ours}, strict=True)
    weights = model.save(out, training={
        "imported_from": Path(path).name, "source": "xvo-official",
        "epoch": report.epoch if isinstance(report.epoch, (int, float, str)) else None,
        "left_out": {reason: len(names) for reason, names in report.left_out.items()},
    })
    return weights, report


def import_maskflownet(path: str | Path, out: str | Path) -> tuple[Path, ImportReport]:
    """``xvo import maskflownet``: MaskFlownet weights (e.g. ``8caNov12-1532_300000.pth``) -> a
    safetensors file of ``encoder.*`` tensors, read by the training key ``init_encoder``."""
    from safetensors.torch import save_file

    from ..fileio import atomic_path
    from .checkpoint import check_finite_weights
    from .network import build_model

    state = plain_state_dict(load_checkpoint(path), path)
    if not all(k.startswith(STAGE2) for k in state):  # the released code adds this prefix on loading
        state = {STAGE2 + k: v for k, v in state.items()}
    own = {f"encoder.{k}": v for k, v in build_model(released_config()).encoder.state_dict().items()}
    names = {k: v for k, v in released_name_map().items() if k.startswith(STAGE2)}
    ours, report = convert_state(state, names, own, path, strict_unknown=False)
    check_finite_weights(ours, path)
    out = Path(out)
    with atomic_path(out) as tmp:
        save_file(ours, str(tmp), metadata={"format": "xvo-encoder/1", "source": "maskflownet",
                                            "imported_from": Path(path).name, "model": PRESET})
    return out, report


__all__ = ["LEFT_OUT", "ImportReport", "convert_state", "import_maskflownet", "import_xvo_checkpoint",
           "left_out_reason", "released_config", "released_name_map"]
