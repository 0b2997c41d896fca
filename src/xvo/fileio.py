"""File access for every command: atomic writes (a killed job never leaves a half-written file
behind) and checked reads (a file that cannot be read or decoded is an :class:`InputError`
naming it, never a traceback)."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .errors import InputError


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with atomic_path(d / "a.txt") as tmp:
    ...     _ = tmp.write_text("hello")
    >>> (d / "a.txt").read_text()
    'hello'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix or ".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp makes 0600 and some writers (safetensors' save_file) reset the mode: set it
        # last, so the result looks like any new file (0644 under the usual umask 022)
        os.chmod(tmp_path, 0o666 & ~_UMASK)
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def file_sha256(path: str | Path, what: str = "file") -> str:
    """The SHA-256 (hex) of a file, read in 1 MiB blocks; an unreadable file is an
    :class:`InputError` naming it and ``what`` it is."""
    import hashlib

    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError as e:
        raise InputError(f"cannot read the {what}: {os_reason(e)}", path) from None
    return h.hexdigest()


def write_json_atomic(path: str | Path, obj: Any, allow_nan: bool = True) -> None:
    """``obj`` as indented JSON at ``path``, atomically; ``allow_nan=False`` refuses NaN and
    infinities (a ValueError) instead of writing tokens that strict JSON readers reject."""
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=allow_nan) + "\n")


def save_figure_atomic(fig: Any, path: str | Path, fmt: str = "png", dpi: int = 150) -> Path:
    """Write a matplotlib ``Figure`` (already on a canvas) to ``path`` as ``fmt``, atomically.

    The one way every plot is written: a killed job leaves the previous figure or none."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=fmt, dpi=dpi)
    return path


# --------------------------------------------------------------------------- checked reads


def os_reason(e: OSError) -> str:
    if isinstance(e, PermissionError):
        return "permission denied"
    if isinstance(e, IsADirectoryError):
        return "is a folder, not a file"
    if isinstance(e, FileNotFoundError):
        return "no such file"
    return e.strerror or type(e).__name__


def read_bytes(path: str | Path, what: str = "file") -> bytes:
    """The bytes of ``path``; a missing, unreadable or folder path is an :class:`InputError`."""
    path = Path(path)
    try:
        return path.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read {what}: {os_reason(e)}", path) from None


def read_text(path: str | Path, what: str = "text file") -> str:
    """``path`` decoded as UTF-8 (newlines normalised to ``\\n``).

    Raises :class:`InputError` naming the file (and the line of the first undecodable byte) for
    binary content, and for a missing, unreadable (permissions) or folder path.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "t.txt"
    >>> _ = p.write_bytes(b"ok\\n\\xff\\n")
    >>> try:
    ...     read_text(p, "times.txt")
    ... except InputError as e:
    ...     print(str(e).split(": ", 1)[1])
    not UTF-8 text (byte 0xff at offset 3): not a valid times.txt
    """
    path = Path(path)
    data = read_bytes(path, what)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise InputError(f"not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start}): not a valid {what}",
                         path, line) from None
    return text.replace("\r\n", "\n").replace("\r", "\n")


def read_json(path: str | Path, what: str = "JSON file", expect: type | None = None) -> Any:
    """Parse ``path`` as JSON; with ``expect`` (``dict`` or ``list``) the top level must be one.

    Every failure (unreadable, not UTF-8, invalid or too deeply nested JSON, wrong top-level
    type) is an :class:`InputError` naming the file and, where known, the line."""
    path = Path(path)
    text = read_text(path, what)
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"invalid JSON ({e.msg}, column {e.colno}): not a valid {what}", path, e.lineno) from None
    except RecursionError:
        raise InputError(f"JSON nested too deeply: not a valid {what}", path) from None
    except ValueError as e:  # an integer of more digits than Python converts (4,300 by default)
        raise InputError(f"a number with too many digits ({str(e).split(';')[0]}): not a valid {what}", path) from None
    if expect is not None and not isinstance(obj, expect):
        want = {dict: "a JSON object", list: "a JSON array"}.get(expect, expect.__name__)
        raise InputError(f"expected {want} at the top level, got {_json_type(obj)}: not a valid {what}", path)
    return obj


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """The JSON objects of ``path``, one a line (a run's ``log.jsonl``).

    A line that is not a JSON object is skipped (a torn last line: a run killed while writing
    it; a blank line); undecodable bytes read as U+FFFD. A missing file holds no records.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "log.jsonl"
    >>> _ = p.write_text('{"step": 1}\\n[2]\\n\\n{"step": 2, "lo')
    >>> read_jsonl(p)
    [{'step': 1}]
    >>> read_jsonl(p.with_name("missing.jsonl"))
    []
    """
    path = Path(path)
    if not path.is_file():
        return []
    records = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict):
            records.append(rec)
    return records


def _json_type(obj: Any) -> str:
    return {dict: "an object", list: "an array", str: "a string", bool: "a boolean", type(None): "null",
            int: "a number", float: "a number"}.get(type(obj), type(obj).__name__)


# --------------------------------------------------------------------------- output folders


def holds_files(folder: str | Path) -> bool:
    """True when ``folder`` (recursively) holds any file or link: a folder of only empty folders
    can be removed without losing anything."""
    return any(p.is_file() or p.is_symlink() or not p.is_dir() for p in Path(folder).rglob("*"))


def check_out_dir(path: str | Path, flag: str = "--out") -> Path:
    """Check that ``path`` can be the output folder of a command, without creating anything.

    Raises :class:`InputError` when ``path`` (or a folder above it) is an existing file, or when
    the nearest existing folder is not writable. Returns ``Path(path)``."""
    p = Path(path)
    if str(path) == "":
        raise InputError(f"{flag}: empty path")
    if p.exists() and not p.is_dir():
        raise InputError(f"{flag} must be a folder, but a file is there", p)
    probe = p
    while not probe.exists():
        if probe.is_symlink():
            raise InputError(f"{flag}: {probe} is a broken symbolic link", p)
        parent = probe.parent
        if parent == probe:
            break
        probe = parent
    if probe.exists() and not probe.is_dir():
        raise InputError(f"{flag}: {probe} is a file, so no folder can be made inside it", p)
    if probe.exists() and not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"{flag}: {'folder' if probe == p else probe} is not writable (permission denied)", p)
    return p
