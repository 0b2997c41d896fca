"""Released-format checkpoints built from the name/shape fixtures in tests/data/released/ (facts
about the authors' files), filled with random numbers: what `xvo import` can be tested with."""

from __future__ import annotations

import math
from pathlib import Path

import torch

DATA = Path(__file__).resolve().parent.parent / "data" / "released"

NARROW = ["encoder.md1=1", "encoder.md2=1", "encoder.pyramid=[8,8,8,8,8,8]", "encoder.dense=[8,8,8,8,8]",
          "encoder.context=[8,8,8,8,8,8]", "encoder.upfeat=4", "transformer.width=32", "transformer.mlp=64",
          "head.hidden=16"]
"""Overrides of the ``released`` preset: its graph with narrow channels and a 3x3 correlation
window, quick to run and to export (add an ``input_size``)."""


def read_shapes(name: str) -> dict[str, tuple[int, ...]]:
    """{tensor name: shape} of a fixture file (``teacher_state.tsv``, ``student_extra_state.tsv``)."""
    out = {}
    for line in (DATA / name).read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        key, shape = line.split("\t")
        out[key] = () if shape == "-" else tuple(int(s) for s in shape.split("x"))
    return out


def random_state(shapes: dict[str, tuple[int, ...]], seed: int = 0, huge: int = 50_000_000) -> dict[str, torch.Tensor]:
    """Random tensors of the given shapes, scaled like trained weights (fan-in), LayerNorm gains ~1.

    A tensor of more than ``huge`` elements (the student's 180 M-parameter audio adapter) is an
    expanded scalar: its shape is exact but the file stores one number."""
    g = torch.Generator().manual_seed(seed)
    state = {}
    for name, shape in shapes.items():
        n = math.prod(shape)
        if not shape:
            state[name] = torch.tensor(0)
        elif n > huge:
            state[name] = torch.full((1,), 0.01).expand(*shape)
        elif name.endswith(("norm1.weight", "norm2.weight", "norm.weight", "running_var")):
            state[name] = 1.0 + 0.1 * torch.randn(shape, generator=g)
        elif len(shape) == 1 or name.endswith("pos_embed"):
            state[name] = 0.02 * torch.randn(shape, generator=g)
        else:
            fan_in = math.prod(shape[1:])
            state[name] = torch.randn(shape, generator=g) * (1.0 / math.sqrt(fan_in))
    return state


def write_training_checkpoint(path: Path, state: dict[str, torch.Tensor], epoch: int = 14) -> Path:
    """A ``torch.save`` file in the released layout: epoch, model_state_dict, optimizer_state_dict
    (SGD, Nesterov momentum, as released), loss, and a PICKLED StepLR scheduler object."""
    params = [torch.nn.Parameter(state["decoder.fc3.weight"].clone()), torch.nn.Parameter(state["decoder.fc3.bias"].clone())]
    opt = torch.optim.SGD(params, lr=5e-4, momentum=0.9, nesterov=True)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=0.99)
    params[0].sum().backward()
    opt.step()
    sched.step()
    torch.save({"epoch": epoch, "model_state_dict": state, "optimizer_state_dict": opt.state_dict(),
                "loss": 0.0123, "scheduler": sched}, path)
    return path
