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


__all__ = ["add_precision_argument"]
