"""The ``xvo`` command. Each module in this package is one subcommand.

A subcommand module defines ``register(subparsers)``, which adds its parser and sets
``func`` to a callable ``run(args) -> int | None``. Modules parse arguments only and
import their heavy dependencies (torch, ...) inside ``run``, so ``xvo --help`` is fast.
User mistakes raise :class:`xvo.errors.XvoError`: printed on one line, exit status 2. The
same holds for an operating-system error on a named file (permission denied, a file where a
folder is needed, ...) and for an error raised inside a DataLoader worker (unwrapped to its one
line). Set ``XVO_TRACEBACK=1`` to see the full traceback as well.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
import traceback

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


_WORKER_PREFIX = "Caught "  # torch's ExceptionWrapper: "Caught X in DataLoader worker process N.\nOriginal Traceback ..."


def one_line(message: str) -> str:
    """The message of an error on one line.

    An error re-raised from a DataLoader worker carries the worker's whole traceback; only its
    last line (the original message) is kept:

    >>> one_line("Caught InputError in DataLoader worker process 0.\\nOriginal Traceback (most recent call "
    ...          "last):\\n  File x\\nxvo.errors.InputError: a.png: unreadable or corrupt image\\n")
    'a.png: unreadable or corrupt image'
    """
    text = str(message)
    if text.startswith(_WORKER_PREFIX) and "\nOriginal Traceback" in text:
        last = [ln for ln in text.splitlines() if ln.strip()][-1]
        head, sep, rest = last.partition(": ")
        text = rest if sep and (head.endswith("Error") or head.endswith("Exception")) else last
    return " ".join(part.strip() for part in text.splitlines() if part.strip())


def os_error_line(e: OSError) -> str:
    """``PATH: reason`` for an operating-system error (permission denied, not a folder, ...)."""
    reason = e.strerror or type(e).__name__
    if isinstance(e, PermissionError):
        reason = "permission denied"
    where = ""
    if e.filename is not None:
        where = f"{os.fsdecode(e.filename)}: "
        if getattr(e, "filename2", None) is not None:
            where = f"{os.fsdecode(e.filename)} -> {os.fsdecode(e.filename2)}: "
    return f"{where}{reason}"


def _command_parser(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.ArgumentParser:
    """The (sub)parser of the command ``args`` were parsed for: ``xvo convert kitti``'s, not ``xvo``'s."""
    while True:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        chosen = getattr(args, subs[0].dest, None) if subs and subs[0].dest != argparse.SUPPRESS else None
        if chosen is None or chosen not in subs[0].choices:
            return parser
        parser = subs[0].choices[chosen]


def parse_args(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> argparse.Namespace:
    """``parser.parse_args``, but an unknown option is reported with the usage of the subcommand
    it was given to (argparse reports it with the top-level usage)."""
    args, extra = parser.parse_known_args(argv)
    if extra:
        _command_parser(parser, args).error(f"unrecognized arguments: {' '.join(extra)}")
    return args


def _quiet_opencv() -> None:
    """OpenCV's own log lines ("[ WARN:0@0.04] ... PNG input buffer is incomplete") would come
    before the one-line error the CLI prints for the same file; a user's OPENCV_LOG_LEVEL wins."""
    if "OPENCV_LOG_LEVEL" in os.environ:
        return
    os.environ["OPENCV_LOG_LEVEL"] = "OFF"  # read when cv2 is first imported
    if "cv2" in sys.modules:  # imported already (xvo.cli.main called from Python)
        from cv2.utils import logging as cv_logging

        cv_logging.setLogLevel(cv_logging.LOG_LEVEL_SILENT)


def main(argv: list[str] | None = None) -> int:
    _quiet_opencv()
    parser = build_parser()
    args = parse_args(parser, argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    show = os.environ.get("XVO_TRACEBACK", "") not in ("", "0")
    try:
        rc = args.func(args)
    except XvoError as e:
        if show:
            traceback.print_exc()
        print(f"xvo {args.command}: error: {one_line(str(e))}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as e:
        from_worker = str(e).startswith(_WORKER_PREFIX)
        if e.errno is None and not from_worker:
            raise  # not about a file: a bug, keep the traceback
        if show:
            traceback.print_exc()
        print(f"xvo {args.command}: error: {one_line(str(e) if from_worker else os_error_line(e))}", file=sys.stderr)
        return 2
    except UnicodeDecodeError as e:  # a text file that is not text, read by a path that did not check
        if show:
            traceback.print_exc()
        print(f"xvo {args.command}: error: an input file is not UTF-8 text ({e.reason} at byte {e.start}); "
              f"check the files given", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"xvo {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
