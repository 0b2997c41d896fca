"""The default inference and training path's runtime settings: precision and memory layout.

Precision: ``auto`` takes bf16 autocast where the hardware computes bf16 natively (a CPU with
one of :data:`BF16_CPU_FLAGS`, for inputs of at least :data:`BF16_MIN_PIXELS`; a CUDA GPU of
compute capability 8.0 or newer) and float32 elsewhere: where oneDNN has to emulate bf16 it is
slower than float32. The pose/uncertainty head runs in float32 under autocast too
(:func:`float32_block`). Layout: channels-last activations and weights on the CPU for inputs of
at least :data:`CHANNELS_LAST_MIN_PIXELS` (the same values; faster oneDNN convolutions).
docs/inference.md explains the choices, docs/benchmarks.md holds the measurements.
"""

from __future__ import annotations

import contextlib
import functools
import platform
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from ..errors import InputError

PRECISIONS = ("auto", "float32", "bf16")
BF16_CPU_FLAGS = frozenset({"avx512_bf16", "amx_bf16"})
"""CPU flags (Linux /proc/cpuinfo names) under which oneDNN computes bf16 natively."""
BF16_MIN_PIXELS = 128 * 128
"""``auto`` takes bf16 on a native-bf16 CPU from this input area: below it the casts between the
layers cost about what the convolutions save."""


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags as Linux names them in /proc/cpuinfo (empty where there is none:
    macOS, Windows; ``auto`` then stays float32 on the CPU)."""
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith(("flags", "Features")):
            return frozenset(line.split(":", 1)[-1].split())
    return frozenset()


@functools.lru_cache(maxsize=1)
def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text(errors="replace").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_description() -> str:
    """One line naming the CPU and the flags its timings depend on, for benchmark records:
    ``"AMD EPYC (avx512f avx512_bf16 avx512_vnni; no AMX)"``."""
    flags = cpu_flags()
    shown = [f for f in ("avx2", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16", "amx_tile") if f in flags]
    amx = "" if "amx_bf16" in flags else "; no AMX"
    return f"{cpu_model()} ({' '.join(shown) or 'no AVX flags'}{amx if 'avx512f' in flags else ''})"


def native_bf16(device: Any = "cpu") -> bool:
    """Whether ``device`` computes bf16 natively: a CPU with one of :data:`BF16_CPU_FLAGS`, a CUDA
    GPU of compute capability >= 8.0."""
    dev = torch.device(device)
    if dev.type == "cpu":
        return bool(BF16_CPU_FLAGS & cpu_flags())
    if dev.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.get_device_capability(dev)[0] >= 8
    return False


def resolve_precision(precision: str, device: Any = "cpu", input_size: tuple[int, int] | list[int] | None = None) -> str:
    """``float32`` and ``bf16`` as asked; ``auto`` -> ``bf16`` where :func:`native_bf16` and, on
    the CPU, the input has at least :data:`BF16_MIN_PIXELS` (``input_size`` (H, W); None: large
    enough), else ``float32``.

    >>> resolve_precision("float32"), resolve_precision("bf16")
    ('float32', 'bf16')
    """
    if precision not in PRECISIONS:
        raise InputError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision != "auto":
        return precision
    if not native_bf16(device):
        return "float32"
    if torch.device(device).type == "cpu" and input_size is not None and input_size[0] * input_size[1] < BF16_MIN_PIXELS:
        return "float32"
    return "bf16"


def inference_context(device: Any, precision: str) -> contextlib.AbstractContextManager:
    """``torch.inference_mode`` plus bf16 autocast when ``precision == "bf16"``."""
    stack = contextlib.ExitStack()
    stack.enter_context(torch.inference_mode())
    if precision == "bf16":
        stack.enter_context(torch.autocast(torch.device(device).type, dtype=torch.bfloat16))
    return stack


def float32_block(forward: Callable[..., Any]) -> Callable[..., Any]:
    """Decorate a module's ``forward`` to run in float32 inside an autocast region: floating
    tensor arguments are cast up and autocast is off for the call (no-op outside autocast)."""

    @functools.wraps(forward)
    def run(self, *args, **kwargs):
        device = next((a.device.type for a in args if isinstance(a, torch.Tensor)), "cpu")
        if not torch.is_autocast_enabled(device):
            return forward(self, *args, **kwargs)
        args = tuple(a.float() if isinstance(a, torch.Tensor) and a.is_floating_point() else a for a in args)
        with torch.autocast(device, enabled=False):
            return forward(self, *args, **kwargs)

    run.runs_in_float32 = True  # lower_precision_weights leaves such a module's weights alone
    return run


CHANNELS_LAST_MIN_PIXELS = 256 * 256
"""Channels-last pays on the CPU from about this input area; below it oneDNN's layout overheads
dominate at batch 1."""


def use_channels_last(device: Any, input_size: tuple[int, int] | list[int]) -> bool:
    """Whether the default path runs channels-last: on the CPU, for inputs of at least
    :data:`CHANNELS_LAST_MIN_PIXELS`."""
    return torch.device(device).type == "cpu" and input_size[0] * input_size[1] >= CHANNELS_LAST_MIN_PIXELS


TRAIN_PRECISIONS = ("auto", "float32", "bf16", "fp16")


def train_precision(setting: str, device: Any) -> str:
    """The autocast precision of training: ``float32``, ``bf16`` or ``fp16`` (CUDA only: with a
    gradient scaler) as asked; ``auto``: bf16 wherever :func:`native_bf16` holds, whatever the
    input size (a training batch has enough work per layer for bf16 to pay: a step of ``small`` at
    batch 32, 96 x 160 measured 1.41x faster, of the flow CNN at 96 x 320 1.65x), float32
    elsewhere. The losses always run in float32."""
    if setting not in TRAIN_PRECISIONS:
        raise InputError(f"precision must be one of {', '.join(TRAIN_PRECISIONS)}, got {setting!r}")
    if setting == "fp16" and torch.device(device).type != "cuda":
        raise InputError("precision fp16 needs a CUDA device (its gradient scaler); on the CPU use bf16 or float32")
    if setting == "auto":
        return "bf16" if native_bf16(device) else "float32"
    return setting


def has_dilated_convolution(model: nn.Module) -> bool:
    """Whether ``model`` holds a convolution with a dilation above 1 (XVO's context network)."""
    return any(isinstance(m, nn.Conv2d) and max(m.dilation) > 1 for m in model.modules())


def train_channels_last(setting: str, device: Any, precision: str = "float32", model: nn.Module | None = None) -> bool:
    """Whether training runs channels-last: ``on`` / ``off`` as asked; ``auto`` on the CPU, where
    oneDNN's training steps are faster in it; GPUs keep the default layout.

    Except: on the CPU in bf16, a model with dilated convolutions trains in the default layout
    (``auto``) or is refused (``on``): oneDNN's bf16 channels-last weight gradient of a dilated
    convolution is NaN or crashes the process (seen with torch 2.13 and 2.14.1 on an AVX512-BF16
    CPU), while its forward is right."""
    if setting not in ("auto", "on", "off"):
        raise InputError(f"channels_last must be auto, on or off, got {setting!r}")
    broken = (precision == "bf16" and torch.device(device).type == "cpu" and model is not None
              and has_dilated_convolution(model))
    if setting == "on" and broken:
        raise InputError("channels_last: on with precision bf16 on the CPU breaks the dilated convolutions' "
                         "gradient (oneDNN); use channels_last: auto or off, or precision: float32")
    if setting != "auto":
        return setting == "on"
    return torch.device(device).type == "cpu" and not broken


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


@contextlib.contextmanager
def lower_precision_weights(model: nn.Module, dtype: torch.dtype = torch.bfloat16) -> Iterator[None]:
    """Within the block the convolution and linear weights (and biases) of ``model`` are ``dtype``
    copies, except inside modules whose forward is a :func:`float32_block`; the float32 tensors
    come back on exit (values, parameter objects and names unchanged). Autocast casts those
    weights to its dtype on every call otherwise, once per frame in a stream; the cast gives the
    same values, so the outputs under autocast do not change."""
    keep = {id(p) for m in model.modules() if getattr(type(m).forward, "runs_in_float32", False)
            for p in m.parameters()}
    changed: list[tuple[nn.Parameter, torch.Tensor]] = []
    for m in model.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            for p in (m.weight, m.bias):
                if p is not None and id(p) not in keep and p.dtype == torch.float32:
                    changed.append((p, p.data))
                    p.data = p.data.to(dtype)
    try:
        yield
    finally:
        for p, data in changed:
            p.data = data


__all__ = ["BF16_CPU_FLAGS", "BF16_MIN_PIXELS", "CHANNELS_LAST_MIN_PIXELS", "PRECISIONS", "TRAIN_PRECISIONS", "channels_last_weights",
           "cpu_description", "cpu_flags", "cpu_model", "float32_block", "has_dilated_convolution", "inference_context",
           "lower_precision_weights",
           "native_bf16",
           "resolve_precision", "to_channels_last", "train_channels_last", "train_precision", "use_channels_last"]
