"""The default inference path's runtime settings: precision and memory layout (docs/inference.md).

Measured on this project's 2-core AVX-512 CPU (no AVX512-BF16 / AMX; docs/benchmarks.md,
"Model inference"): channels-last activations and weights make the oneDNN convolutions and the
correlation ~25 % faster at 384 x 640 with the same outputs (1e-7), slower at small inputs; bf16 autocast is 2.3x
*slower* there (oneDNN emulates bf16) and moves the pose by ~1e-3 m, so the default stays
float32 and channels-last; ONNX Runtime measured slower than eager PyTorch, torch.compile's
first call takes minutes. ``precision="bf16"`` stays available for CPUs with native bf16.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch
import torch.nn as nn

from ..errors import InputError

PRECISIONS = ("auto", "float32", "bf16")


def resolve_precision(precision: str, device: Any = "cpu") -> str:
    """``auto`` -> ``float32`` on every device (bf16 costs ~1e-3 m of pose: see the module
    docstring); ``float32`` and ``bf16`` (autocast) as asked."""
    if precision not in PRECISIONS:
        raise InputError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return "float32" if precision == "auto" else precision


def inference_context(device: Any, precision: str) -> contextlib.AbstractContextManager:
    """``torch.inference_mode`` plus bf16 autocast when ``precision == "bf16"``."""
    stack = contextlib.ExitStack()
    stack.enter_context(torch.inference_mode())
    if precision == "bf16":
        stack.enter_context(torch.autocast(torch.device(device).type, dtype=torch.bfloat16))
    return stack


CHANNELS_LAST_MIN_PIXELS = 256 * 256
"""Channels-last pays on the CPU from about this input area: at ``paper``'s 384 x 640 it is ~25 %
faster, at ``small``'s 96 x 160 ~25 % slower at batch 1 (oneDNN's layout overheads dominate)."""


def use_channels_last(device: Any, input_size: tuple[int, int] | list[int]) -> bool:
    """Whether the default path runs channels-last: on the CPU, for inputs of at least
    :data:`CHANNELS_LAST_MIN_PIXELS` (measured, docs/benchmarks.md)."""
    return torch.device(device).type == "cpu" and input_size[0] * input_size[1] >= CHANNELS_LAST_MIN_PIXELS


def train_channels_last(setting: str, device: Any) -> bool:
    """Whether training runs channels-last: ``on`` / ``off`` as asked; ``auto`` on the CPU
    (training steps measured 1.25x faster for ``small`` and 1.10x for the plain CNN at batch 32,
    one thread: docs/benchmarks.md); GPUs keep the default layout (not measured)."""
    if setting not in ("auto", "on", "off"):
        raise InputError(f"channels_last must be auto, on or off, got {setting!r}")
    if setting != "auto":
        return setting == "on"
    return torch.device(device).type == "cpu"


def to_channels_last(x: torch.Tensor) -> torch.Tensor:
    """A (B, C, H, W) tensor in channels-last layout (the same values)."""
    return x.contiguous(memory_format=torch.channels_last)


@contextlib.contextmanager
def channels_last_weights(model: nn.Module, enabled: bool = True) -> Iterator[None]:
    """Within the block the 4-D convolution weights of ``model`` are channels-last (values and
    parameter objects unchanged, so state-dict names, optimisers and checkpoints do not notice);
    the previous layout is restored on exit."""
    changed: list[nn.Parameter] = []
    if enabled:
        for m in model.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)) and m.weight.dim() == 4:
                w = m.weight
                if not w.is_contiguous(memory_format=torch.channels_last):
                    w.data = to_channels_last(w.data)
                    changed.append(w)
    try:
        yield
    finally:
        for w in changed:
            w.data = w.data.contiguous()


__all__ = ["CHANNELS_LAST_MIN_PIXELS", "PRECISIONS", "channels_last_weights", "inference_context", "resolve_precision", "to_channels_last",
           "train_channels_last", "use_channels_last"]
