"""KITTI odometry: the common layout *is* the KITTI layout, so read it in place.

``dataroot/sequences/<seq>/image_2/*.png``, ``times.txt``, ``calib.txt`` and
``dataroot/poses/<seq>.txt`` (sequences 00-10 only) are used as they are. :func:`check_kitti`
validates a download; :func:`convert_kitti` writes a *view* (symlinks by default) with a
``meta.json`` per sequence, for example to pick another camera folder or a separate poses folder.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ... import __version__
from ...errors import InputError
from ...fileio import check_out_dir
from ...layout import (
    SequenceInfo,
    SequencePaths,
    check_name,
    list_sequences,
    read_calib,
    read_image,
    read_sequence,
    write_meta,
)
from . import is_complete, place_file, start_sequence

KITTI_FPS = 10.0
PRODUCER = "xvo convert kitti"


def _names(root: Path, seqs: Sequence[str] | None) -> list[str]:
    names = [check_name(s, "seqs: sequence name") for s in seqs] if seqs else list_sequences(root)
    missing = [s for s in names if not (root / "sequences" / s).is_dir()]
    if missing:
        raise InputError(f"no such KITTI sequence(s) {missing}", root / "sequences")
    return names


def check_kitti(dataroot: str | Path, seqs: Sequence[str] | None = None) -> list[SequenceInfo]:
    """Validate KITTI odometry sequences in place (frames contiguous, one time and one pose per
    frame); returns what each holds. Errors name the sequence and file."""
    root = Path(dataroot)
    return [read_sequence(root, s) for s in _names(root, seqs)]


def convert_kitti(dataroot: str | Path, out: str | Path, seqs: Sequence[str] | None = None, camera: str = "image_2",
                  poses_dir: str | Path | None = None, mode: str = "symlink", overwrite: bool = False) -> list[str]:
    """Write a view of KITTI odometry at ``out``: ``image_2`` taken from ``camera`` (image_0 ...
    image_3), times, calib and poses (from ``poses_dir``, default ``dataroot/poses``) placed by
    ``mode`` (symlink, hardlink or copy), plus meta.json. Returns the sequences written. A
    sequence without a pose file (KITTI's test sequences 11-21) is written without ground truth:
    usable for inference and pseudo-labels, not as a teacher's training data."""
    root, out = Path(dataroot), check_out_dir(out)
    if root.resolve() == out.resolve():
        raise InputError("out must differ from dataroot (KITTI is read in place; no conversion needed)", out)
    check_name(camera, "camera: camera folder")
    pdir = Path(poses_dir) if poses_dir else root / "poses"
    if poses_dir and not pdir.is_dir():
        raise InputError("poses_dir: no such folder (expected <seq>.txt files in the KITTI pose format)", pdir)
    names = _names(root, seqs)
    written = []
    for seq in names:
        src = SequencePaths(root, seq)
        cam_dir = src.dir / camera
        if not cam_dir.is_dir():
            raise InputError(f"sequence {seq}: no {camera}/ folder", src.dir)
        source_id = f"kitti:{src.dir.resolve()}:{camera}"
        if not overwrite and is_complete(out, seq, source_id):
            continue
        if src.calib.is_file():
            read_calib(src.calib)  # garbage calib.txt is an error naming the file and line
        dst = start_sequence(out, seq, PRODUCER, source_id)
        frames = sorted(p for p in cam_dir.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        for f in frames:
            place_file(f, dst.image_dir / f.name, mode)
        for name in ("times.txt", "calib.txt"):
            if (src.dir / name).is_file():
                place_file(src.dir / name, dst.dir / name, mode)
        pose_file = pdir / f"{seq}.txt"
        if pose_file.is_file():
            place_file(pose_file, dst.poses, "copy")
        info = read_sequence(out, seq)  # validates the view: counts, contiguity, times
        h, w = read_image(info.frame_path(0)).shape[:2]
        write_meta(dst.meta, {
            "source": "kitti", "source_id": source_id, "producer": PRODUCER, "version": __version__,
            "sequence": seq, "camera": camera, "frames": info.num_frames, "fps": KITTI_FPS,
            "resolution": [w, h], "poses": info.poses is not None, "audio": False, "link": mode, "complete": True,
        })
        written.append(seq)
    return written
