"""nuScenes -> the common layout, from the devkit's JSON tables (no nuscenes-devkit needed).

For every scene, all ``CAM_FRONT`` sample_data records (key frames *and* sweeps, about 12 Hz)
whose sample belongs to the scene are taken in timestamp order. The absolute camera pose is
``T_world_cam = ego_pose(t) @ calibrated_sensor`` (nuScenes quaternions are (w, x, y, z)),
re-based so that the first pose is the identity. The nuScenes camera frame already is the KITTI
camera convention (x right, y down, z forward), so no axis change is needed. Times are seconds
since the scene's first frame (timestamps are in microseconds); the scene's region is
``log.location``. Images are linked or copied as ``image_2/000000.jpg ...``; ``calib.txt`` holds
the camera intrinsics.

Reading the tables directly keeps the dependency list short: nuscenes-devkit pulls in plotting,
shapely, pycocotools and more, and offers nothing needed here beyond these joins.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ... import __version__
from ...errors import InputError, MissingFileError
from ...fileio import check_out_dir, read_json
from ...geometry import make_pose, quaternion_to_rotation, rebase
from ...layout import check_name, frame_name, write_calib, write_meta, write_poses, write_times
from . import (
    drop_repeated_times,
    is_complete,
    place_file,
    require_fields,
    source_file,
    start_sequence,
)

PRODUCER = "xvo convert nuscenes"
MAX_COORDINATE_M = 1e7  # map coordinates beyond 10,000 km are corrupt

CHANNEL = "CAM_FRONT"
TABLES: dict[str, tuple[str, ...]] = {
    "scene": ("token", "log_token", "name", "nbr_samples", "first_sample_token"),
    "sample": ("token", "timestamp", "scene_token"),
    "sample_data": ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp",
                    "filename", "is_key_frame"),
    "ego_pose": ("token", "timestamp", "rotation", "translation"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "sensor": ("token", "channel", "modality"),
    "log": ("token", "location"),
}
OPTIONAL_INT_FIELDS = ("width", "height")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _numbers(n: int):
    def check(v: Any) -> str | None:
        if isinstance(v, list) and len(v) == n and all(_is_number(x) for x in v):
            return None
        return f"a list of {n} finite numbers"
    return check


def _matrix_or_empty(v: Any) -> str | None:
    if isinstance(v, list) and (v == [] or (len(v) == 3 and all(
            isinstance(row, list) and len(row) == 3 and all(_is_number(x) for x in row) for row in v))):
        return None
    return "a 3 x 3 list of finite numbers (or [] for a sensor without intrinsics)"


def _type(tp: type, label: str):
    def check(v: Any) -> str | None:
        ok = isinstance(v, tp) and not (tp is int and (isinstance(v, bool) or abs(v) >= 2**62))
        return None if ok else label
    return check


_STR, _INT, _BOOL = _type(str, "a string"), _type(int, "an integer (below 2**62)"), _type(bool, "true or false")
FIELD_TYPES = {
    "timestamp": _INT, "nbr_samples": _INT, "is_key_frame": _BOOL,
    "rotation": _numbers(4), "translation": _numbers(3), "camera_intrinsic": _matrix_or_empty,
    "name": _STR, "filename": _STR, "channel": _STR, "modality": _STR, "location": _STR,
}


def check_types(record: dict[str, Any], fields: tuple[str, ...], path: Path, where: str) -> None:
    """Every field of ``record`` has the devkit's type (tokens strings, timestamps integers in
    microseconds, rotation 4 and translation 3 finite numbers, ...): else an :class:`InputError`
    naming the file, the record and the field."""
    for f in fields + tuple(k for k in OPTIONAL_INT_FIELDS if k in record):
        check = FIELD_TYPES.get(f, _STR if f == "token" or f.endswith("_token") else _INT if f in OPTIONAL_INT_FIELDS else None)
        if check is None:
            continue
        want = check(record[f])
        if want is not None:
            got = repr(record[f])
            raise InputError(f"{where}: field '{f}' must be {want}, got {got[:60]}{'...' if len(got) > 60 else ''}", path)


def load_table(version_dir: Path, name: str) -> list[dict[str, Any]]:
    """Read ``<version_dir>/<name>.json`` and check every record has the devkit's fields."""
    path = version_dir / f"{name}.json"
    if not path.is_file():
        raise MissingFileError(f"{path}: nuScenes table missing (expected the devkit's {name}.json in {version_dir})")
    records = read_json(path, f"nuScenes {name}.json table", expect=list)
    fields = TABLES[name]
    for k, r in enumerate(records):
        require_fields(r, fields, path, f"record {k}")
        check_types(r, fields, path, f"record {k}")
    return records


def _pose(rotation_wxyz: Sequence[float], translation: Sequence[float], path: Path, where: str) -> np.ndarray:
    q = np.asarray(rotation_wxyz, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    if q.shape != (4,) or t.shape != (3,) or not (np.isfinite(q).all() and np.isfinite(t).all()) or np.linalg.norm(q) < 1e-9:
        raise InputError(f"{where}: expected rotation [w, x, y, z] and translation [x, y, z], got {list(q)} {list(t)}", path)
    if not 0.5 < np.linalg.norm(q) < 2.0 or np.abs(t).max() > MAX_COORDINATE_M:
        raise InputError(f"{where}: rotation must be a unit quaternion and translation within {MAX_COORDINATE_M:g} m, "
                         f"got {list(q)} {list(t)}", path)
    return make_pose(quaternion_to_rotation(q[[1, 2, 3, 0]]), t)


class NuScenesTables:
    """The joined tables of one nuScenes version (e.g. ``v1.0-trainval``)."""

    def __init__(self, dataroot: str | Path, version: str = "v1.0-trainval"):
        self.dataroot = Path(dataroot)
        self.version_dir = self.dataroot / version
        if not self.version_dir.is_dir():
            raise MissingFileError(f"{self.version_dir}: no such nuScenes version folder (the dataroot holds "
                                   f"samples/, sweeps/ and {version}/)")
        self.version = version
        t = {name: load_table(self.version_dir, name) for name in TABLES}
        self.scenes = t["scene"]
        self.logs = {r["token"]: r for r in t["log"]}
        self.ego = {r["token"]: r for r in t["ego_pose"]}
        self.calib = {r["token"]: r for r in t["calibrated_sensor"]}
        sensors = {r["token"]: r for r in t["sensor"]}
        cam_sensor = {tok for tok, r in sensors.items() if r["channel"] == CHANNEL}
        if not cam_sensor:
            raise InputError(f"no sensor with channel {CHANNEL}", self.version_dir / "sensor.json")
        cam_calib = {tok for tok, r in self.calib.items() if r["sensor_token"] in cam_sensor}
        sample_scene = {r["token"]: r["scene_token"] for r in t["sample"]}
        self.frames: dict[str, list[dict[str, Any]]] = defaultdict(list)
        sd_path = self.version_dir / "sample_data.json"
        for k, r in enumerate(t["sample_data"]):
            if r["calibrated_sensor_token"] not in cam_calib:
                continue
            scene = sample_scene.get(r["sample_token"])
            if scene is None:
                raise InputError(f"record {k}: sample_token {r['sample_token']} not in sample.json", sd_path)
            self.frames[scene].append(r)
        for recs in self.frames.values():
            recs.sort(key=lambda r: r["timestamp"])

    def region(self, scene: dict[str, Any]) -> str:
        log = self.logs.get(scene["log_token"])
        if log is None:
            raise InputError(f"scene {scene['name']}: log_token {scene['log_token']} not in log.json", self.version_dir / "log.json")
        return str(log["location"])

    def select(self, scenes: Sequence[str] | None = None, regions: Sequence[str] | None = None) -> list[dict[str, Any]]:
        """Scenes by name or token (default all), optionally only those of ``regions``."""
        chosen = self.scenes
        if scenes:
            wanted = set(scenes)
            chosen = [s for s in chosen if s["name"] in wanted or s["token"] in wanted]
            found = {s["name"] for s in chosen} | {s["token"] for s in chosen}
            missing = sorted(wanted - found)
            if missing:
                raise InputError(f"no such scene(s) {missing[:10]} in {self.version}", self.version_dir / "scene.json")
        if regions:
            known = {str(log["location"]) for log in self.logs.values()}
            bad = sorted(set(regions) - known)
            if bad:
                raise InputError(f"unknown region(s) {bad}; this version has {sorted(known)}", self.version_dir / "log.json")
            chosen = [s for s in chosen if self.region(s) in set(regions)]
        return chosen

    def check_names(self, scenes: Sequence[dict[str, Any]]) -> None:
        """Every scene name must be a safe, unique folder name (before anything is written)."""
        path = self.version_dir / "scene.json"
        index = {id(s): k for k, s in enumerate(self.scenes)}
        seen: dict[str, str] = {}
        for s in scenes:
            where = f"record {index.get(id(s), '?')}: field 'name'"
            check_name(s["name"], f"{where}: scene name", path)
            if s["name"] in seen:
                raise InputError(f"{where}: scene name {s['name']!r} is used by scenes {seen[s['name']]} and "
                                 f"{s['token']} (one folder each needed)", path)
            seen[s["name"]] = s["token"]

    def camera_track(self, scene: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, list[Path], np.ndarray, list[dict]]:
        """(times (N,), camera-to-world poses (N, 4, 4) re-based, image paths, K (3, 3), records)."""
        recs = self.frames.get(scene["token"], [])
        if len(recs) < 2:
            raise InputError(f"scene {scene['name']}: {len(recs)} {CHANNEL} frames (need at least 2)",
                             self.version_dir / "sample_data.json")
        ts = np.array([r["timestamp"] for r in recs], dtype=np.int64)
        keep = drop_repeated_times(ts)
        if len(keep) < 2:
            raise InputError(f"scene {scene['name']}: its {len(recs)} {CHANNEL} frames share {len(keep)} timestamp "
                             "(need at least 2 distinct ones: no motion can be timed)", self.version_dir / "sample_data.json")
        recs = [recs[k] for k in keep]
        poses, paths = [], []
        for r in recs:
            ego = self.ego.get(r["ego_pose_token"])
            cal = self.calib.get(r["calibrated_sensor_token"])
            if ego is None:
                raise InputError(f"sample_data {r['token']}: ego_pose_token not in ego_pose.json", self.version_dir / "ego_pose.json")
            T_world_ego = _pose(ego["rotation"], ego["translation"], self.version_dir / "ego_pose.json", f"ego_pose {ego['token']}")
            T_ego_cam = _pose(cal["rotation"], cal["translation"], self.version_dir / "calibrated_sensor.json",
                              f"calibrated_sensor {cal['token']}")
            poses.append(T_world_ego @ T_ego_cam)
            img = source_file(self.dataroot, r["filename"], self.version_dir / "sample_data.json",
                              f"sample_data {r['token']}: field 'filename'")
            if not img.is_file():
                raise InputError(f"scene {scene['name']}: image of sample_data {r['token']} is missing", img)
            paths.append(img)
        cal0 = self.calib[recs[0]["calibrated_sensor_token"]]
        K = np.asarray(cal0["camera_intrinsic"], dtype=np.float64)  # types checked on loading
        if K.shape != (3, 3) or not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
            raise InputError(f"calibrated_sensor {cal0['token']}: field 'camera_intrinsic' must be a 3 x 3 camera "
                             f"matrix (fx, fy > 0, last row 0 0 1), got {cal0['camera_intrinsic']}",
                             self.version_dir / "calibrated_sensor.json")
        times = (np.array([r["timestamp"] for r in recs], dtype=np.int64) - int(recs[0]["timestamp"])) / 1e6
        return times, rebase(np.stack(poses)), paths, K, recs


def convert_nuscenes(dataroot: str | Path, out: str | Path, version: str = "v1.0-trainval",
                     scenes: Sequence[str] | None = None, regions: Sequence[str] | None = None,
                     mode: str = "symlink", overwrite: bool = False, progress: bool = False) -> list[str]:
    """Convert nuScenes scenes to ``out/sequences/<scene name>``; returns the scenes written
    (complete ones from an earlier run are skipped)."""
    from tqdm import tqdm

    out = check_out_dir(out)
    tables = NuScenesTables(dataroot, version)
    chosen = tables.select(scenes, regions)
    tables.check_names(chosen)
    written = []
    for scene in tqdm(chosen, unit="scene", disable=not progress, desc="nuscenes"):
        seq = str(scene["name"])
        source_id = f"nuscenes:{version}:{scene['token']}"
        if not overwrite and is_complete(out, seq, source_id):
            continue
        times, poses, images, K, recs = tables.camera_track(scene)
        paths = start_sequence(out, seq, PRODUCER, source_id)
        for i, img in enumerate(images):
            place_file(img, paths.image_dir / frame_name(i, img.suffix.lower()), mode)
        write_times(paths.times, times)
        write_calib(paths.calib, K)
        write_poses(out, seq, poses)
        dt = np.diff(times)
        w, h = recs[0].get("width"), recs[0].get("height")
        write_meta(paths.meta, {
            "source": "nuscenes", "source_id": source_id, "producer": PRODUCER, "version": __version__,
            "nuscenes_version": version, "scene": seq, "scene_token": scene["token"], "region": tables.region(scene),
            "channel": CHANNEL, "frames": len(images), "key_frames": int(sum(bool(r["is_key_frame"]) for r in recs)),
            "fps": round(float(1.0 / np.median(dt)), 3), "max_gap_s": round(float(dt.max()), 6),
            "resolution": [w, h] if w and h else None, "start_timestamp_us": int(recs[0]["timestamp"]),
            "poses": True, "audio": False, "link": mode, "complete": True,
        })
        written.append(seq)
    return written
