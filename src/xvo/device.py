"""Which torch device a command runs on: one rule for training, inference and the CLI."""

from __future__ import annotations

import torch

from .errors import InputError


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """The device called ``name``: ``auto`` (the process's GPU when CUDA is available, else the
    CPU; ``local_rank`` picks the GPU under torchrun), ``cpu``, ``cuda`` or ``cuda:N``.

    An unknown name, or CUDA asked for where there is none, is an :class:`InputError`.

    >>> resolve_device("cpu")
    device(type='cpu')
    >>> try:
    ...     resolve_device("gpu0")
    ... except InputError as e:
    ...     print(e)
    device: unknown device 'gpu0' (use auto, cpu, cuda, cuda:N)
    """
    if name == "auto":
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise InputError(f"device: unknown device {name!r} (use auto, cpu, cuda, cuda:N)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device: {name} requested but CUDA is not available")
    return dev
