"""Generate synthetic sequences in the common layout (docs/layout.md), resumably.

Per sequence, written through :mod:`xvo.layout`: ``image_2/`` RGB frames, ``depth/`` (KITTI
uint16 PNG, metres), ``mask/`` (1 vehicle, 2 pedestrian: moving objects only; parked cars are
background), ``flow/`` (KITTI flow PNG, forward i -> i+1, N - 1 files), ``times.txt``,
``calib.txt`` (P2 = [K | 0]), ``audio.wav`` (stereo 44.1 kHz), ``poses/<seq>.txt`` (KITTI
camera-to-world, full float64 precision) and ``meta.json``: written first with
``"complete": false`` and rewritten last with ``"complete": true``. A rerun skips complete
sequences and redoes interrupted ones; it never deletes a folder it did not write.
With ``exact=True`` float copies are added beside the PNGs: ``depth/000000.npy`` (float32
metres, 0 = invalid) and ``flow/000000.npy`` (float32 (H, W, 2), NaN = invalid).

>>> import tempfile
>>> root = tempfile.mkdtemp()
>>> p = generate_sequence("kitti", frames=3, scale=0.05, seed=1, out_root=root, seq_name="00")
>>> from xvo.layout import read_sequence
>>> info = read_sequence(root, "00")
>>> info.num_frames, info.has_flow, info.has_audio, info.poses.shape
(3, True, True, (3, 4, 4))
"""

from __future__ import annotations

import contextlib
import hashlib
import shutil
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import InputError
from ..fileio import atomic_path
from ..layout import (
    AUDIO_RATE,
    SequencePaths,
    frame_name,
    read_meta,
    write_audio,
    write_calib,
    write_depth,
    write_flow,
    write_image,
    write_mask,
    write_meta,
    write_times,
)
from ..trajectory import write_kitti
from .audio import Source, synthesize
from .paths import CameraPath, path_from_poses, procedural_path
from .presets import SceneSettings, draw_settings, get_preset
from .world import CLASS_PEDESTRIAN, World, build_world

PRODUCER = "xvo synth"
SCALE_RANGE = (0.01, 4.0)  # resolution scales of a preset that render in reasonable time and memory


@dataclass
class Scene:
    """Everything random about one sequence, drawn; render frames with ``renderer``."""

    preset: str
    seed: int
    settings: SceneSettings
    path: CameraPath
    world: World
    renderer: object  # render.Renderer
    sensor: object  # sensor.Sensor
    audio_seed: int

    @property
    def frames(self) -> int:
        return len(self.path.times)


def load_trajectory(path: str | Path, frames: int | None = None) -> np.ndarray:
    """Camera-to-world poses (N, 4, 4) from a KITTI or TUM file, the first ``frames`` of them."""
    from ..trajectory import read_trajectory

    path = Path(path)
    if not path.is_file():
        raise InputError("trajectory file not found", path)
    poses = read_trajectory(path).poses
    if frames is not None:
        if frames > len(poses):
            raise InputError(f"{frames} frames asked for, but the trajectory has only {len(poses)} poses", path)
        poses = poses[:frames]
    if len(poses) < 2:
        raise InputError("a trajectory needs at least 2 poses", path)
    return poses


def build_scene(preset: str, frames: int | None, scale: float = 0.25, seed: int = 0,
                trajectory: str | Path | np.ndarray | None = None, *, device: str = "cpu",
                sensor: bool = True, time_of_day: str | None = None, weather: str | None = None,
                focal_scale: float = 1.0, traffic_scale: float = 1.0,
                crossings_per_km: float | None = None, texture: float = 0.0, street: str = "avenue") -> Scene:
    """Draw settings, camera path, world and look of one sequence from ``seed``."""
    from .render import Look, Renderer
    from .sensor import Sensor

    p = get_preset(preset)
    if trajectory is None and (frames is None or frames < 2):
        raise InputError(f"need at least 2 frames, got {frames}")
    streams = np.random.SeedSequence(int(seed)).spawn(6)
    rng = [np.random.default_rng(s) for s in streams]
    st = draw_settings(p, scale, rng[0], time_of_day=time_of_day, weather=weather, focal_scale=focal_scale,
                       traffic_scale=traffic_scale, crossings_per_km=crossings_per_km, texture=texture,
                       street=street)
    if trajectory is None:
        path = procedural_path(int(frames), st, rng[1])
    else:
        if isinstance(trajectory, np.ndarray):
            poses, source = trajectory[:frames] if frames else trajectory, "poses"
        else:
            poses, source = load_trajectory(trajectory, frames), str(trajectory)
        path = path_from_poses(poses, st, source)
    world = build_world(path, st, rng[2])
    look = Look.draw(st, rng[3])
    renderer = Renderer(world, path, st, look, device=device)
    sens = Sensor(st.height, st.width, int(streams[4].generate_state(1)[0]), effects=sensor,
                  night=look.night, rain=look.wet, device=device)
    return Scene(preset, int(seed), st, path, world, renderer, sens, int(streams[5].generate_state(1)[0]))


def scene_audio(scene: Scene, events: bool = True) -> np.ndarray:
    """Stereo audio (S, 2) of a scene: ego sound, passing road users, rain, ambient events."""
    w, path = scene.world, scene.path
    sources = []
    Tc_inv = np.linalg.inv(path.poses_g)
    for g in np.nonzero(w.group_moving)[0]:
        pos_g = w.group_poses[g, :, :3, 3]
        rel = np.einsum("nij,nj->ni", Tc_inv[:, :3, :3], pos_g) + Tc_inv[:, :3, 3]
        sources.append(Source(rel, w.group_speed[g], 2 if w.group_class[g] == CLASS_PEDESTRIAN else 1))
    return synthesize(path.times, path.speed, np.random.default_rng(scene.audio_seed),
                      fps=scene.settings.fps, sources=sources, rain=scene.settings.weather == "rain",
                      events=events)


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    import torch

    if n is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


# Frames rendered at once (threads; one torch thread each). 1 measured fastest on 2 cores,
# where the sensor and writing already run beside the renderer.
RENDER_THREADS = 1


def _label_png() -> dict:
    """PNG settings of the depth and flow labels: zlib level 1 with the Up row filter encodes
    these smooth uint16 images 1.3-1.5x faster than OpenCV's default and into about half the
    bytes. RGB and masks keep OpenCV's default, the fastest for them."""
    import cv2

    return {"png_compression": 1, "png_filter": getattr(cv2, "IMWRITE_PNG_FILTER_UP", None)}


def _write_frame(sp: SequencePaths, i: int, img, depth, mask, flow, valid, exact: bool) -> None:
    write_image(sp.image_dir / frame_name(i), img)
    write_depth(sp.depth_dir / frame_name(i), depth, **_label_png())
    write_mask(sp.mask_dir / frame_name(i), mask)
    if exact:
        with atomic_path(sp.depth_dir / frame_name(i, ".npy")) as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, depth.astype(np.float32))
    if flow is not None:
        write_flow(sp.flow_dir / frame_name(i), flow, valid, **_label_png())
        if exact:
            f = np.where(valid[..., None], flow, np.nan).astype(np.float32)
            with atomic_path(sp.flow_dir / frame_name(i, ".npy")) as tmp:
                with open(tmp, "wb") as fh:
                    np.save(fh, f)


def _finish_frame(scene: Scene, sp: SequencePaths, i: int, fr, exact: bool) -> None:
    """Sensor and writing of one rendered frame (frames in order: the sensor has state)."""
    img = scene.sensor(fr.linear, i, fr.flow)
    flow = fr.flow.cpu().numpy() if fr.flow is not None else None
    valid = fr.flow_valid.cpu().numpy() if fr.flow_valid is not None else None
    _write_frame(sp, i, img, fr.depth.cpu().numpy(), fr.mask.cpu().numpy(), flow, valid, exact)


def _params(preset, frames, scale, seed, trajectory, sensor, exact, audio, time_of_day, weather,
            focal_scale: float = 1.0, traffic_scale: float = 1.0, crossings_per_km: float | None = None,
            texture: float = 0.0, street: str = "avenue") -> dict:
    return {"preset": preset, "frames": frames, "scale": float(scale), "seed": int(seed),
            "trajectory": None if trajectory is None else str(trajectory), "sensor_effects": bool(sensor),
            "exact": bool(exact), "audio": bool(audio), "time_of_day_override": time_of_day,
            "weather_override": weather, "focal_scale": float(focal_scale),
            "traffic_scale": float(traffic_scale),
            "crossings_per_km": None if crossings_per_km is None else float(crossings_per_km),
            "texture": float(texture), "street": street}


# Generation settings added after the first release, with the value that sequences written
# before them were made with: such a sequence is complete for that value only.
_LATER_PARAMS = {"traffic_scale": 1.0, "crossings_per_km": None, "texture": 0.0, "street": "avenue"}


def is_complete(out_root: str | Path, seq_name: str, params: dict | None = None) -> bool:
    """True when ``seq_name`` was fully written (meta.json with ``complete``); with ``params``,
    raise :class:`InputError` when it was written with other settings."""
    sp = SequencePaths(Path(out_root), seq_name)
    if not sp.meta.is_file():
        return False
    meta = read_meta(sp.meta)
    if not meta.get("complete") or meta.get("producer") != PRODUCER:
        return False
    if params is not None:
        old = meta.get("generation", {})
        old = {k: v for k, v in _LATER_PARAMS.items() if k in params} | old
        diff = [k for k in params if k in old and old[k] != params[k]]
        if diff:
            raise InputError(
                f"sequence {seq_name} exists with other settings ({', '.join(f'{k}={old[k]!r}' for k in diff)}); "
                "use another --out or delete it", sp.dir)
    return True


def generate_sequence(preset: str, frames: int | None, scale: float = 0.25, seed: int = 0,
                      out_root: str | Path = ".", seq_name: str = "00",
                      trajectory: str | Path | np.ndarray | None = None, *, device: str = "cpu",
                      sensor: bool = True, exact: bool = False, audio: bool = True,
                      time_of_day: str | None = None, weather: str | None = None, focal_scale: float = 1.0,
                      traffic_scale: float = 1.0, crossings_per_km: float | None = None, texture: float = 0.0,
                      street: str = "avenue", threads: int | None = 1, progress: Callable[[int], None] | None = None) -> Path:
    """Render and write one sequence; returns its folder. Skips a complete one (same settings).

    ``frames=None`` with a trajectory takes all its poses. ``progress(n)`` is called with the
    number of frames just finished. ``threads`` sets torch's CPU threads while rendering (1 is
    fastest for these small images on a shared machine; None leaves it)."""
    out_root = Path(out_root)
    if isinstance(trajectory, np.ndarray):
        tr_key = "poses sha1:" + hashlib.sha1(np.ascontiguousarray(trajectory, dtype=np.float64).tobytes()).hexdigest()
    else:
        tr_key = trajectory
    params = _params(preset, frames, scale, seed, tr_key, sensor, exact, audio, time_of_day, weather, focal_scale,
                     traffic_scale, crossings_per_km, texture, street)
    sp = SequencePaths(out_root, seq_name)
    if is_complete(out_root, seq_name, params):
        return sp.dir
    _start_sequence(sp, seq_name, params)
    with _torch_threads(threads if device == "cpu" else None):
        scene = build_scene(preset, frames, scale, seed, trajectory, device=device, sensor=sensor,
                            time_of_day=time_of_day, weather=weather, focal_scale=focal_scale,
                            traffic_scale=traffic_scale, crossings_per_km=crossings_per_km, texture=texture,
                            street=street)
        n = scene.frames
        for d in (sp.image_dir, sp.depth_dir, sp.mask_dir, sp.flow_dir):
            d.mkdir(parents=True, exist_ok=True)
        _render_frames(scene, sp, exact, audio, progress)
    st = scene.settings
    write_times(sp.times, scene.path.times)
    write_calib(sp.calib, st.K)
    write_kitti(sp.poses, scene.path.poses)  # exact: a given trajectory comes back bit for bit
    write_meta(sp.meta, _sequence_meta(scene, preset, seed, n, audio, exact, params))
    return sp.dir


def _start_sequence(sp: SequencePaths, seq_name: str, params: dict) -> None:
    """Clear our own interrupted sequence (our meta.json, not complete) and start ``sp`` afresh;
    anything else already there is not ours to delete: an error."""
    ours = False
    if sp.dir.exists():
        meta = read_meta(sp.meta) if sp.meta.is_file() else {}
        ours = meta.get("producer") == PRODUCER
        if not ours and any(sp.dir.iterdir()):
            raise InputError(f"sequence {seq_name} exists and was not written by xvo synth; "
                             "refusing to overwrite it (use another --out)", sp.dir)
    if sp.poses.exists() or sp.poses.is_symlink():
        # only the pose file of our own interrupted sequence may go; one beside an empty or
        # missing folder belongs to someone else (another run, the user's own data)
        if not ours:
            raise InputError(f"sequence {seq_name}: a pose file is there that xvo synth did not write; refusing "
                             "to overwrite it (use another --out)", sp.poses)
        sp.poses.unlink()  # before the folder: a kill in between leaves our folder, never a stray pose file
    if sp.dir.exists():
        shutil.rmtree(sp.dir)
    sp.dir.mkdir(parents=True)
    write_meta(sp.meta, {"producer": PRODUCER, "version": __version__, "generation": params, "complete": False})


def _render_frames(scene, sp: SequencePaths, exact: bool, audio: bool, progress: Callable[[int], None] | None) -> None:
    """Render, finish and write every frame of ``scene`` (and its audio) into ``sp``.

    A pipeline over threads (torch, NumPy and OpenCV release the GIL in their kernels, so the
    stages overlap on the cores): RENDER_THREADS render frames ahead, one worker applies the
    sensor and writes each frame, in order (auto-exposure is smoothed over frames), and audio,
    which depends only on the path and the world, runs beside them."""
    n = scene.frames
    with ThreadPoolExecutor(max_workers=RENDER_THREADS) as render_pool, \
            ThreadPoolExecutor(max_workers=1) as frames_pool, ThreadPoolExecutor(max_workers=1) as audio_pool:
        audio_job = audio_pool.submit(scene_audio, scene) if audio else None
        rendering = [render_pool.submit(scene.renderer.render, i) for i in range(min(n, RENDER_THREADS + 1))]
        pending = []
        for i in range(n):
            fr = rendering[i].result()
            rendering[i] = None  # free the frame once it is handed on
            if i + RENDER_THREADS + 1 < n:
                rendering.append(render_pool.submit(scene.renderer.render, i + RENDER_THREADS + 1))
            pending.append(frames_pool.submit(_finish_frame, scene, sp, i, fr, exact))
            if len(pending) > 2:
                pending.pop(0).result()
                if progress is not None:
                    progress(1)
        for f in pending:
            f.result()
            if progress is not None:
                progress(1)
        if audio_job is not None:
            write_audio(sp.audio, audio_job.result())


def _sequence_meta(scene, preset: str, seed: int, n: int, audio: bool, exact: bool, params: dict) -> dict:
    st = scene.settings
    return {
        "source": "synthetic", "producer": PRODUCER, "version": __version__, "preset": preset,
        "seed": int(seed), "frames": n, "fps": st.fps, "width": st.width, "height": st.height,
        "intrinsics": {"fx": st.K[0, 0], "fy": st.K[1, 1], "cx": st.K[0, 2], "cy": st.K[1, 2]},
        "K": np.asarray(st.K).tolist(), "audio": bool(audio), "audio_rate": AUDIO_RATE,
        "time_of_day": st.time_of_day, "weather": st.weather, "camera_height": st.camera_height,
        "mount_deg": {"pitch": st.pitch_deg, "roll": st.roll_deg, "yaw": st.yaw_deg},
        "path": scene.path.source,
        "mask": "moving objects only: 1 vehicle, 2 pedestrian; parked cars and the world are 0",
        "depth": "metres (KITTI uint16 PNG, m*256)" + ("; float32 .npy beside" if exact else ""),
        "flow": "forward i -> i+1 (KITTI flow PNG)" + ("; float32 .npy beside, NaN invalid" if exact else ""),
        "generation": params, "complete": True,
    }


def sequence_names(count: int) -> list[str]:
    width = max(2, len(str(count - 1)))
    return [f"{i:0{width}d}" for i in range(count)]


def sequence_seed(seed: int, index: int) -> int:
    """Seed of the ``index``-th sequence of a dataset generated with ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def plan(sequences: int | None, trajectory: str | Path | None) -> list[tuple[str, Path | None]]:
    """(sequence name, trajectory file or None) for each sequence to generate."""
    if trajectory is not None:
        tp = Path(trajectory)
        if tp.is_dir():
            files = sorted(p for p in tp.iterdir() if p.suffix == ".txt" and p.is_file())
            if not files:
                raise InputError("no *.txt trajectory files in the folder", tp)
            if sequences is not None:
                if sequences > len(files):
                    raise InputError(f"{sequences} sequences asked for, but only {len(files)} trajectory files", tp)
                files = files[:sequences]
            return [(f.stem, f) for f in files]
        if not tp.is_file():
            raise InputError("no such trajectory file or folder", tp)
        n = 1 if sequences is None else sequences
        return [(name, tp) for name in sequence_names(n)]
    if sequences is None or sequences < 1:
        raise InputError(f"need at least one sequence, got {sequences}")
    return [(name, None) for name in sequence_names(sequences)]


def generate(preset: str, sequences: int | None, frames: int | None, scale: float, seed: int,
             out: str | Path, trajectory: str | Path | None = None, *, show_progress: bool = True,
             workers: int = 1, **kwargs) -> list[str]:
    """Generate a dataset of sequences under ``out`` (resumable); returns the sequence names.

    ``workers > 1`` renders that many sequences at once in separate processes; ``kwargs`` go
    to :func:`generate_sequence` (device, sensor, exact, audio, time_of_day, weather,
    focal_scale, traffic_scale, crossings_per_km, texture, street)."""
    get_preset(preset)  # fail early on a bad name
    if not (isinstance(seed, int) and 0 <= seed < 2**63):
        raise InputError(f"seed must be an integer in [0, 2**63), got {seed}")
    if trajectory is None and (frames is None or frames < 2):
        raise InputError(f"frames must be at least 2, got {frames}")
    if not (SCALE_RANGE[0] <= scale <= SCALE_RANGE[1]):
        raise InputError(f"scale must be in [{SCALE_RANGE[0]:g}, {SCALE_RANGE[1]:g}], got {scale}")
    jobs = plan(sequences, trajectory)
    lengths = [len(load_trajectory(traj, frames)) if traj is not None else frames for _, traj in jobs]
    from tqdm import tqdm

    out = Path(out)
    bar = tqdm(total=int(sum(lengths)), unit="frame", desc=f"xvo synth {preset}", disable=not show_progress)
    todo = []
    try:
        for k, ((name, traj), n) in enumerate(zip(jobs, lengths, strict=True)):
            s = sequence_seed(seed, k)
            p = _params(preset, frames, scale, s, traj, kwargs.get("sensor", True), kwargs.get("exact", False),
                        kwargs.get("audio", True), kwargs.get("time_of_day"), kwargs.get("weather"),
                        kwargs.get("focal_scale", 1.0), kwargs.get("traffic_scale", 1.0),
                        kwargs.get("crossings_per_km"), kwargs.get("texture", 0.0),
                        kwargs.get("street", "avenue"))
            if is_complete(out, name, p):
                bar.update(n)
            else:
                todo.append((preset, frames, scale, s, out, name, traj))
        if workers <= 1 or len(todo) <= 1:
            for job in todo:
                generate_sequence(*job, progress=bar.update, **kwargs)
        else:
            _run_parallel(todo, workers, bar, kwargs)
    finally:
        bar.close()
    return [name for name, _ in jobs]


def _worker(job: tuple, kwargs: dict, queue) -> str:
    generate_sequence(*job, progress=queue.put, **kwargs)
    return job[5]


def _run_parallel(todo: list[tuple], workers: int, bar, kwargs: dict) -> None:
    """Sequences in ``workers`` processes (one torch thread each); progress through a queue."""
    import multiprocessing as mp
    import queue as queue_mod
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        q = manager.Queue()
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx) as ex:
            futures = {ex.submit(_worker, job, kwargs, q) for job in todo}
            while futures:
                done, futures = wait(futures, timeout=0.2, return_when=FIRST_COMPLETED)
                while True:
                    try:
                        bar.update(q.get_nowait())
                    except queue_mod.Empty:
                        break
                for f in done:
                    f.result()  # re-raise a worker's error
