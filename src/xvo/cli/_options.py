"""Options that several commands share, defined once (light: no torch import, so ``xvo --help`` stays fast)."""

from __future__ import annotations

import argparse


def add_precision_argument(parser: argparse.ArgumentParser) -> None:
    """``--precision`` of the commands that run a model (``run``, ``label``)."""
    parser.add_argument("--precision", choices=("auto", "float32", "bf16"), default="auto",
                        help="auto (default): bf16 autocast where the hardware computes bf16 natively (a CPU with "
                        "AVX512-BF16 or AMX, a GPU of compute capability 8+) for network inputs of at least 128x128, "
                        "float32 elsewhere; bf16 moves a pose by about 1e-3 m and is 1.4-2.3x faster there "
                        "(docs/inference.md). float32 or bf16 force one")


def config_from_flags(build, flags: dict[str, str], **fields):
    """``build(**fields)`` (a typed config, which checks its own ranges); an error about one of
    ``fields`` names the flag the user typed, ``flags[field]``, beside the field:
    ``--batch (batch_size) must be ...``."""
    from ..errors import InputError

    try:
        return build(**fields)
    except InputError as e:
        message = str(e)
        for field, flag in flags.items():
            if message.startswith(field + " ") or message.startswith(field + ":"):
                raise InputError(f"{flag} ({field}){message[len(field):]}") from None
        raise


__all__ = ["add_precision_argument", "config_from_flags"]
