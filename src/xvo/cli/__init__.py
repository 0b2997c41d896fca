"""The ``xvo`` command. Each module in this package is one subcommand.

A subcommand module defines ``register(subparsers)``, which adds its parser and sets
``func`` to a callable ``run(args) -> int | None``. Modules parse arguments only and
import their heavy dependencies (torch, ...) inside ``run``, so ``xvo --help`` is fast.
User mistakes raise :class:`xvo.errors.XvoError`: printed on one line, exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

from .. import __version__
from ..errors import XvoError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="xvo",
        description="Calibration-free, metric-scale monocular visual odometry (XVO).",
    )
    parser.add_argument("--version", action="version", version=f"xvo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if mod.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{mod.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except XvoError as e:
        print(f"xvo {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"xvo {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
