"""Argoverse 2 sensor logs -> the common layout (needs ``pyarrow`` to read the .feather tables).

Per log ``<dataroot>/<split>/<log_id>/``:

- images ``sensors/cameras/<camera>/<timestamp_ns>.jpg`` (ring cameras 20 Hz, stereo 20 Hz),
  subsampled to ``fps`` (default 10) by timestamp with the nearest-frame policy of
  :mod:`xvo.data.sampling`;
- ``city_SE3_egovehicle.feather`` (timestamp_ns, qw, qx, qy, qz, tx_m, ty_m, tz_m): the ego pose,
  taken at the image timestamp when listed, else interpolated between the two nearest poses
  (linear in translation, spherical in rotation); images outside the pose table's time span are
  dropped (counted in meta.json);
- ``calibration/egovehicle_SE3_sensor.feather`` (sensor_name, qw.., tx_m..) and
  ``calibration/intrinsics.feather`` (sensor_name, fx_px, fy_px, cx_px, cy_px, ..., width_px,
  height_px).

Camera pose = ``city_SE3_egovehicle(t) @ egovehicle_SE3_sensor``, re-based to the first frame.
AV2 camera frames are x right, y down, z forward: already the KITTI convention. The official
``av2`` package is not needed (it pulls in a large stack for these three tables).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from ... import __version__
from ...errors import InputError, MissingFileError, XvoError
from ...fileio import check_out_dir
from ...geometry import make_pose, quaternion_to_rotation, rebase
from ...layout import (
    check_name,
    frame_name,
    name_problem,
    write_calib,
    write_meta,
    write_poses,
    write_times,
)
from ..sampling import select_nearest
from . import is_complete, place_file, start_sequence

POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
EXTRINSIC_COLUMNS = ("sensor_name", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
INTRINSIC_COLUMNS = ("sensor_name", "fx_px", "fy_px", "cx_px", "cy_px", "width_px", "height_px")
PRODUCER = "xvo convert argoverse2"
CAMERAS = ("ring_front_center", "ring_front_left", "ring_front_right", "ring_rear_left", "ring_rear_right",
           "ring_side_left", "ring_side_right", "stereo_front_left", "stereo_front_right")


def read_feather(path: Path, columns: Sequence[str]) -> dict[str, np.ndarray]:
    """Columns of a .feather table as NumPy arrays; :class:`InputError` for a wrong schema."""
    try:
        import pyarrow.feather as feather
    except ImportError:  # pragma: no cover - depends on the install
        raise XvoError("reading Argoverse 2 needs pyarrow: pip install pyarrow") from None
    if not path.is_file():
        raise MissingFileError(f"{path}: Argoverse 2 table missing")
    try:
        table = feather.read_table(path)
    except Exception as e:  # pyarrow raises ArrowInvalid, OSError, ...
        raise InputError(f"unreadable feather table ({e})", path) from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise InputError(f"wrong schema: missing column(s) {missing}; found {table.column_names} "
                         f"(expected {list(columns)})", path)
    out = {c: table.column(c).to_numpy(zero_copy_only=False) for c in columns}
    for c in columns:
        if c != "sensor_name" and not np.issubdtype(out[c].dtype, np.number):
            raise InputError(f"wrong schema: column {c} must be numeric, got {table.schema.field(c).type}", path)
        if c != "sensor_name" and not np.isfinite(out[c].astype(np.float64)).all():
            raise InputError(f"column {c} holds NaN or infinite values", path)
    return out


MAX_TRANSLATION_M = 1e7  # a city frame spans kilometres; beyond this a pose is corrupt
QUATERNION_NORM_TOLERANCE = 1e-3  # the tables store unit quaternions in float64


def _poses_from(cols: dict[str, np.ndarray], path: Path, rows: np.ndarray | slice = slice(None)) -> np.ndarray:
    """(N, 4, 4) poses of the table rows ``rows``; a quaternion that is not a unit one or a
    translation beyond MAX_TRANSLATION_M is an :class:`InputError` naming the table and row."""
    q = np.stack([cols["qx"][rows], cols["qy"][rows], cols["qz"][rows], cols["qw"][rows]], -1).astype(np.float64)
    t = np.stack([cols["tx_m"][rows], cols["ty_m"][rows], cols["tz_m"][rows]], -1).astype(np.float64)
    index = np.arange(len(cols["qw"]))[rows]
    norm = np.linalg.norm(q, axis=-1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE)
    if len(bad):
        raise InputError(f"row {int(index[bad[0]])}: quaternion (qw, qx, qy, qz) of norm {norm[bad[0]]:.6g}, expected "
                         f"a unit quaternion ({len(bad)} such row(s))", path)
    far = np.flatnonzero(np.abs(t).max(-1) > MAX_TRANSLATION_M)
    if len(far):
        raise InputError(f"row {int(index[far[0]])}: translation {t[far[0]].tolist()} m is beyond "
                         f"{MAX_TRANSLATION_M:g} m ({len(far)} such row(s))", path)
    return make_pose(quaternion_to_rotation(q), t)


def _intrinsics(intr: dict[str, np.ndarray], row: int, path: Path) -> np.ndarray:
    """K (3, 3) of the intrinsics row; focal lengths and image size must be positive, the
    principal point inside the image."""
    fx, fy, cx, cy = (float(intr[k][row]) for k in ("fx_px", "fy_px", "cx_px", "cy_px"))
    w, h = float(intr["width_px"][row]), float(intr["height_px"][row])
    if fx <= 0 or fy <= 0 or w <= 0 or h <= 0:
        raise InputError(f"row {row}: fx {fx:g}, fy {fy:g}, width {w:g}, height {h:g} px: all must be positive", path)
    if not (0 <= cx <= w and 0 <= cy <= h):
        raise InputError(f"row {row}: principal point ({cx:g}, {cy:g}) px lies outside the {w:g} x {h:g} image", path)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def interpolate_poses(times_ns: np.ndarray, poses: np.ndarray, query_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses (M, 4, 4) at ``query_ns`` from a table (times (N,), poses (N, 4, 4)); returns the
    poses and a mask of the queries inside the table's span (outside: identity, masked out)."""
    from scipy.spatial.transform import Rotation

    order = np.argsort(times_ns, kind="stable")
    times_ns, poses = times_ns[order], poses[order]
    inside = (query_ns >= times_ns[0]) & (query_ns <= times_ns[-1])
    out = np.tile(np.eye(4), (len(query_ns), 1, 1))
    if not inside.any():
        return out, inside
    q = query_ns[inside]
    if len(times_ns) == 1:
        out[inside] = poses[0]
        return out, inside
    # exact int64 arithmetic for the nanosecond times, float only for the fraction
    k = np.clip(np.searchsorted(times_ns, q, side="right") - 1, 0, len(times_ns) - 2)
    t0, t1 = times_ns[k], times_ns[k + 1]
    frac = np.where(t1 > t0, (q - t0).astype(np.float64) / np.maximum(t1 - t0, 1), 0.0)
    trans = poses[k, :3, 3] * (1 - frac)[:, None] + poses[k + 1, :3, 3] * frac[:, None]
    Ra, Rb = Rotation.from_matrix(poses[k, :3, :3]), Rotation.from_matrix(poses[k + 1, :3, :3])
    delta = (Ra.inv() * Rb).as_rotvec()  # slerp: Ra exp(frac log(Ra^-1 Rb))
    rots = (Ra * Rotation.from_rotvec(delta * frac[:, None])).as_matrix()
    out[inside] = make_pose(rots, trans)
    return out, inside


def _sensor_row(cols: dict[str, np.ndarray], sensor: str, path: Path) -> int:
    names = [str(s) for s in cols["sensor_name"]]
    if sensor not in names:
        raise InputError(f"no row for sensor {sensor!r} (sensors: {sorted(set(names))})", path)
    return names.index(sensor)


def list_logs(dataroot: str | Path, split: str) -> list[str]:
    d = Path(dataroot) / split
    if not d.is_dir():
        raise MissingFileError(f"{d}: no such Argoverse 2 split folder (the dataroot holds train/, val/, test/)")
    return sorted(p.name for p in d.iterdir() if p.is_dir() and (p / "sensors").is_dir() and name_problem(p.name) is None)


def camera_track(log_dir: Path, camera: str = "ring_front_center", fps: float = 10.0) -> dict[str, Any]:
    """Subsampled frames of one log: times (s), re-based camera poses, image paths, K and counts."""
    cam_dir = log_dir / "sensors" / "cameras" / camera
    if not cam_dir.is_dir():
        raise InputError(f"log {log_dir.name}: no images for camera {camera}", cam_dir)
    stamps, files = [], []
    for p in cam_dir.iterdir():
        if p.suffix.lower() not in (".jpg", ".jpeg", ".png"):
            continue
        try:
            stamps.append(int(p.stem))
        except ValueError:
            raise InputError("image name is not a timestamp in nanoseconds (<timestamp_ns>.jpg)", p) from None
        files.append(p)
    if len(files) < 2:
        raise InputError(f"log {log_dir.name}: {len(files)} {camera} images (need at least 2)", cam_dir)
    order = np.argsort(stamps, kind="stable")
    ts = np.array(stamps, dtype=np.int64)[order]
    files = [files[k] for k in order]
    pose_path = log_dir / "city_SE3_egovehicle.feather"
    ego = read_feather(pose_path, POSE_COLUMNS)
    ext_path = log_dir / "calibration" / "egovehicle_SE3_sensor.feather"
    ext = read_feather(ext_path, EXTRINSIC_COLUMNS)
    intr_path = log_dir / "calibration" / "intrinsics.feather"
    intr = read_feather(intr_path, INTRINSIC_COLUMNS)
    T_ego_cam = _poses_from(ext, ext_path, np.array([_sensor_row(ext, camera, ext_path)]))[0]
    r = _sensor_row(intr, camera, intr_path)
    K = _intrinsics(intr, r, intr_path)
    ego_ts = ego["timestamp_ns"].astype(np.int64)
    T_city_ego, inside = interpolate_poses(ego_ts, _poses_from(ego, pose_path), ts)
    if not inside.any():
        raise InputError(f"log {log_dir.name}: no {camera} image lies within the pose table's time span", pose_path)
    ts, files, T_city_ego = ts[inside], [f for f, ok in zip(files, inside, strict=True) if ok], T_city_ego[inside]
    keep = select_nearest([Fraction(int(t - ts[0]), 10**9) for t in ts], fps)
    poses = rebase(T_city_ego[keep] @ T_ego_cam)
    return {
        "times": (ts[keep] - ts[keep][0]) / 1e9, "poses": poses, "images": [files[k] for k in keep], "K": K,
        "start_ns": int(ts[keep][0]), "dropped_outside_poses": int((~inside).sum()),
        "source_frames": int(len(order)), "resolution": [int(intr["width_px"][r]), int(intr["height_px"][r])],
    }


def convert_argoverse2(dataroot: str | Path, out: str | Path, split: str = "test", logs: Sequence[str] | None = None,
                       camera: str = "ring_front_center", fps: float = 10.0, mode: str = "symlink",
                       overwrite: bool = False, progress: bool = False) -> list[str]:
    """Convert Argoverse 2 sensor logs to ``out/sequences/<log_id>``; returns the logs written
    (complete ones from an earlier run are skipped)."""
    from tqdm import tqdm

    if camera not in CAMERAS:
        raise InputError(f"unknown camera {camera!r}; choose from {', '.join(CAMERAS)}")
    if not (math.isfinite(fps) and 0 < fps <= 1000):
        raise InputError(f"fps must be a finite rate in (0, 1000], got {fps}")
    out = check_out_dir(out)
    available = list_logs(dataroot, split)
    names = [check_name(n, "logs: log id") for n in logs] if logs else available
    missing = sorted(set(names) - set(available))
    if missing:
        raise InputError(f"no such log(s) {missing[:10]} in split {split}", Path(dataroot) / split)
    written = []
    for log_id in tqdm(names, unit="log", disable=not progress, desc="argoverse2"):
        log_dir = Path(dataroot) / split / log_id
        source_id = f"argoverse2:{split}:{log_id}:{camera}:{fps}"
        if not overwrite and is_complete(out, log_id, source_id):
            continue
        track = camera_track(log_dir, camera, fps)
        paths = start_sequence(out, log_id, PRODUCER, source_id)
        for i, img in enumerate(track["images"]):
            place_file(img, paths.image_dir / frame_name(i, img.suffix.lower()), mode)
        write_times(paths.times, track["times"])
        write_calib(paths.calib, track["K"])
        write_poses(out, log_id, track["poses"])
        write_meta(paths.meta, {
            "source": "argoverse2", "source_id": source_id, "producer": PRODUCER, "version": __version__,
            "split": split, "log_id": log_id, "camera": camera, "fps": float(fps), "frames": len(track["images"]),
            "source_frames": track["source_frames"], "dropped_outside_poses": track["dropped_outside_poses"],
            "resolution": track["resolution"], "start_timestamp_ns": track["start_ns"],
            "poses": True, "audio": False, "link": mode, "complete": True,
        })
        written.append(log_id)
    return written
