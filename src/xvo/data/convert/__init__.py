"""Converters of public driving datasets into the common layout (docs/layout.md).

- :mod:`.kitti`: KITTI odometry is already the layout: validated in place, or exposed as a view.
- :mod:`.nuscenes`: nuScenes CAM_FRONT key frames and sweeps from the devkit's JSON tables.
- :mod:`.argoverse2`: Argoverse 2 sensor logs (a ring or stereo camera), subsampled to 10 Hz.

Every converter writes ``meta.json`` twice: first ``{"complete": false, "producer": ...}`` when
it starts a sequence, last the full record with ``"complete": true``. A complete sequence is
skipped on a rerun, an incomplete one *of this converter* is redone; a folder the converter did
not write is never deleted (the run stops with an error instead; a folder holding only empty
folders is removed). Every name that becomes a path
(scene names, log ids, sequence names, a table's file names) is checked first: nothing outside
``--out`` is written or removed, and nothing outside ``--dataroot`` is read through a table.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import numpy as np

from ... import __version__
from ...errors import InputError
from ...fileio import holds_files
from ...layout import SequencePaths, check_name, read_meta, write_meta

LINK_MODES = ("symlink", "hardlink", "copy")


def place_file(src: Path, dst: Path, mode: str) -> None:
    """Put ``src`` at ``dst`` by symlink (absolute), hard link (falls back to copy across
    file systems) or copy."""
    if mode not in LINK_MODES:
        raise ValueError(f"link mode must be one of {LINK_MODES}, got {mode!r}")
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.is_symlink() or dst.exists():
        dst.unlink()
    if mode == "symlink":
        os.symlink(src.resolve(), dst)
    elif mode == "hardlink":
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)
    else:
        shutil.copy2(src, dst)


def is_complete(out_root: Path, seq: str, source: str) -> bool:
    """True when ``seq`` was fully converted from ``source`` (meta.json is written last)."""
    meta_path = SequencePaths(out_root, seq).meta
    if not meta_path.is_file():
        return False
    meta = read_meta(meta_path)
    if meta.get("complete") and meta.get("source_id") == source:
        return True
    if meta.get("complete"):
        raise InputError(f"sequence {seq} already exists from another source ({meta.get('source_id')}); use another --out",
                         meta_path.parent)
    return False


def start_sequence(out_root: Path, seq: str, producer: str, source_id: str) -> SequencePaths:
    """Clear what an interrupted run of ``producer`` left of ``seq``, mark the sequence as
    started (an incomplete meta.json) and return its paths.

    Raises :class:`InputError` rather than delete a folder (or pose file) that ``producer`` did
    not write: only an incomplete sequence whose meta.json names ``producer`` (or an empty
    folder) is removed."""
    paths = SequencePaths(out_root, check_name(seq))
    if paths.dir.is_symlink() or (paths.dir.exists() and not paths.dir.is_dir()):
        raise InputError(f"sequence {seq}: not a folder; refusing to replace it (use another --out)", paths.dir)
    if paths.dir.is_dir():
        meta = read_meta(paths.meta) if paths.meta.is_file() else {}
        if meta.get("producer") == producer:
            shutil.rmtree(paths.dir)
        elif not holds_files(paths.dir):
            shutil.rmtree(paths.dir)
        else:
            raise InputError(f"sequence {seq} exists and was not written by {producer}; refusing to delete it "
                             "(use another --out)", paths.dir)
        paths.poses.unlink(missing_ok=True)  # the pose file of our own interrupted sequence
    elif paths.poses.exists() or paths.poses.is_symlink():
        raise InputError(f"sequence {seq}: a pose file is there without its sequence; refusing to overwrite it "
                         "(use another --out)", paths.poses)
    paths.dir.mkdir(parents=True)
    write_meta(paths.meta, {"producer": producer, "version": __version__, "source_id": source_id, "complete": False})
    paths.image_dir.mkdir()
    return paths


def source_file(dataroot: Path, name: object, table: Path, where: str) -> Path:
    """``dataroot / name`` for a file name read from a dataset table; ``name`` must be a relative
    path that stays inside ``dataroot`` (no absolute path, drive, ``..`` or backslash)."""
    if not isinstance(name, str) or not name:
        raise InputError(f"{where}: expected a file name (a non-empty string), got {name!r}", table)
    parts = PurePosixPath(name).parts
    if (PurePosixPath(name).is_absolute() or PureWindowsPath(name).drive or "\\" in name or "\x00" in name
            or ".." in parts):
        raise InputError(f"{where}: file name {name!r} must be a relative path inside --dataroot "
                         "(no absolute path, '..' or backslash)", table)
    return dataroot.joinpath(*parts)


def drop_repeated_times(times: np.ndarray) -> np.ndarray:
    """Indices to keep so that ``times`` becomes strictly increasing (first of equal times)."""
    keep = [0]
    for k in range(1, len(times)):
        if times[k] > times[keep[-1]]:
            keep.append(k)
    return np.array(keep, dtype=np.int64)


def require_fields(record: Any, fields: tuple[str, ...], path: Path, where: str) -> None:
    if not isinstance(record, dict):
        raise InputError(f"{where}: expected a JSON object, got {type(record).__name__}", path)
    missing = [f for f in fields if f not in record]
    if missing:
        raise InputError(f"{where}: missing field(s) {missing} (expected {list(fields)})", path)

