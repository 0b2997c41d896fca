"""Converters of public driving datasets into the common layout (layout.md).

- :mod:`.kitti`: KITTI odometry is already the layout: validated in place, or exposed as a view.
- :mod:`.nuscenes`: nuScenes CAM_FRONT key frames and sweeps from the devkit's JSON tables.
- :mod:`.argoverse2`: Argoverse 2 sensor logs (a ring or stereo camera), subsampled to 10 Hz.

Every converter writes ``meta.json`` last: it marks a complete sequence, so an interrupted
conversion resumes (complete sequences are skipped, incomplete ones redone).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import InputError
from ...layout import SequencePaths, read_meta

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


def start_sequence(out_root: Path, seq: str) -> SequencePaths:
    """Clear what an interrupted run left of ``seq`` and return its paths."""
    paths = SequencePaths(out_root, seq)
    if paths.dir.exists():
        shutil.rmtree(paths.dir)
    paths.poses.unlink(missing_ok=True)
    paths.image_dir.mkdir(parents=True)
    return paths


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
