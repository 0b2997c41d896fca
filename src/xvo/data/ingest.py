"""Unlabelled video -> the common layout (``xvo ingest``), with PyAV.

One video becomes one sequence ``<out>/sequences/<name>/``:

- ``image_2/000000.jpg ...``: frames subsampled *by timestamp* to ``fps`` (nearest frame to each
  tick ``k / fps``, see :mod:`xvo.data.sampling`), rotated upright from the rotation metadata
  (display matrix, or the legacy ``rotate`` tag), resized so the longer side is at most
  ``max_side`` (never enlarged);
- ``times.txt``: the kept frames' true timestamps in seconds, 0 = first video frame;
- ``audio.wav``: the soundtrack on the same clock, stereo 44.1 kHz 16-bit (mono is duplicated,
  more channels are down-mixed), trimmed or zero-padded to the video duration. A video without
  an audio track gets *no* audio.wav and ``"audio": false`` in meta.json; a digitally silent track
  (peak under :data:`SILENT_PEAK`) is written and marked ``"audio_silent": true``: the dataset then
  treats the sequence as having no audio;
- ``meta.json``: source, duration, rates, resolutions, rotation, audio, producer, version.

A sequence is written in a scratch folder ``<out>/.ingest-tmp/<name>.<random>.part/`` and moved
into place only when complete, so ``sequences/<name>/meta.json`` doubles as the completion marker:
re-running skips finished videos, a failed (corrupt, truncated) video leaves nothing behind, and
the scratch folders a killed run left of a sequence are removed when that sequence is redone.
A sequence folder that ``xvo ingest`` did not write is never replaced.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import InputError
from ..fileio import check_out_dir, holds_files
from ..layout import (
    AUDIO_RATE,
    SequencePaths,
    check_name,
    frame_name,
    read_meta,
    write_audio,
    write_image,
    write_meta,
    write_times,
)
from .sampling import TickSelector, as_fraction

VIDEO_EXTS = (".mp4", ".mkv", ".mov", ".avi", ".webm", ".m4v", ".mpg", ".mpeg", ".ts", ".mts", ".flv", ".wmv", ".3gp")
TMP_DIR = ".ingest-tmp"
TMP_SUFFIX = ".part"
PRODUCER = "xvo ingest"
# A stream that ends this much before its declared duration is treated as truncated.
SILENT_PEAK = 1e-4
"""An audio track whose largest sample is below this (-80 dBFS) is digitally silent: a camera that
recorded no sound (zeros, or a few 16-bit steps of dither). A microphone in a moving car records
road and engine noise far above it. meta.json says ``audio_silent`` and the audio task skips it."""
TRUNCATION_TOLERANCE_S = 1.0
TRUNCATION_TOLERANCE_FRAC = 0.05
# A shorter shortfall than that, but more than this many frames, is kept with a warning (meta
# ``ended_early_s``): the tail of a file cut while it was copied.
EARLY_END_FRAMES = 2


@dataclass
class IngestOptions:
    """What ``xvo ingest`` does to each video."""

    fps: float = 10.0
    max_side: int | None = 640  # None or 0: keep the source resolution
    jpeg_quality: int = 95
    audio: bool = True  # False: never write audio.wav (meta says audio: false)

    def __post_init__(self) -> None:
        # named as the fields (the CLI's flags are the same words: --fps, --max-side, ...)
        try:
            fps_ok = as_fraction(self.fps) > 0
        except (TypeError, ValueError, OverflowError):  # NaN, inf, not a number
            fps_ok = False
        if not fps_ok:
            raise InputError(f"fps must be a positive number, got {self.fps}")
        if self.max_side is not None and self.max_side < 0:
            raise InputError(f"max_side must be >= 0 (0 or None: the source size), got {self.max_side}")
        if not 1 <= self.jpeg_quality <= 100:
            raise InputError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")


@dataclass
class IngestResult:
    """Outcome for one source: ``status`` is 'done', 'skipped' (already complete) or 'failed'."""

    source: str
    seq: str
    status: str
    frames: int = 0
    duration: float = 0.0
    error: str = ""
    meta: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- names and discovery


def find_videos(inputs: Iterable[str | Path]) -> list[Path]:
    """Video files named in ``inputs``; folders are searched recursively (by extension), sorted."""
    found: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found += sorted(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in VIDEO_EXTS)
        elif p.is_file():
            found.append(p)
        else:
            raise InputError("no such video file or folder", p)
    seen, unique = set(), []
    for p in found:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


def sanitize_name(stem: str) -> str:
    """A sequence name from a file stem: runs of characters other than ``[A-Za-z0-9_.-]`` -> ``_``."""
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", stem).strip("._")
    return name or "video"


def sequence_names(sources: Sequence[Path]) -> list[str]:
    """Sequence name of each source: its sanitised file stem; stems shared by several sources get
    ``-<6 hex of the absolute path's SHA-1>`` so names stay stable across resumed runs."""
    stems = [sanitize_name(p.stem) for p in sources]
    counts: dict[str, int] = {}
    for s in stems:
        counts[s] = counts.get(s, 0) + 1
    return [s if counts[s] == 1 else f"{s}-{_path_hash(p)}" for s, p in zip(stems, sources, strict=True)]


def _path_hash(p: Path) -> str:
    return hashlib.sha1(str(p.resolve()).encode()).hexdigest()[:6]


# --------------------------------------------------------------------------- decoding helpers


def _rotation_ccw(stream: Any, frame: Any) -> int:
    """Counter-clockwise degrees (0/90/180/270) that make the frame upright."""
    rot = getattr(frame, "rotation", None)  # display matrix, PyAV >= 13
    if rot is None or rot == 0:
        tag = stream.metadata.get("rotate") if stream.metadata else None
        if tag is not None:
            try:
                rot = -int(float(tag))  # the legacy tag is clockwise
            except ValueError:
                rot = 0
    rot = int(round((rot or 0) / 90.0)) * 90 % 360
    return rot


def _output_size(w: int, h: int, max_side: int | None) -> tuple[int, int]:
    if not max_side or max(w, h) <= max_side:
        return w, h
    s = max_side / max(w, h)
    return max(1, int(round(w * s))), max(1, int(round(h * s)))


def _frame_rgb(frame: Any, size: tuple[int, int], rot_ccw: int) -> np.ndarray:
    w, h = size
    if (w, h) != (frame.width, frame.height):
        frame = frame.reformat(width=w, height=h, format="rgb24", interpolation="AREA")
    rgb = frame.to_ndarray(format="rgb24")
    if rot_ccw:
        rgb = np.ascontiguousarray(np.rot90(rgb, rot_ccw // 90))
    return rgb


class _AudioCollector:
    """Resamples decoded audio frames to 44.1 kHz and places them on the video clock."""

    def __init__(self, stream: Any, origin: Fraction | None):
        import av

        self.stream = stream
        cc = stream.codec_context
        channels = getattr(cc, "channels", None) or len(getattr(cc.layout, "channels", ())) or 2
        self.mono = channels == 1
        self.source_channels = int(channels)
        self.resampler = av.AudioResampler(format="s16", layout="mono" if self.mono else "stereo", rate=AUDIO_RATE)
        self.chunks: list[np.ndarray] = []
        self.start: Fraction | None = None  # time of the first decoded audio sample
        self.origin = origin

    def add(self, frame: Any) -> None:
        if self.start is None and frame.pts is not None and frame.time_base is not None:
            self.start = frame.pts * frame.time_base
        for out in self.resampler.resample(frame):
            self._take(out)

    def _take(self, out: Any) -> None:
        a = out.to_ndarray()  # packed s16: (1, n * channels)
        self.chunks.append(a.reshape(-1, 1 if self.mono else 2))

    def finish(self, origin: Fraction, duration: Fraction) -> np.ndarray:
        """(round(duration * 44100), 2) int16 samples; sample 0 is time ``origin``."""
        for out in self.resampler.resample(None):
            self._take(out)
        a = np.concatenate(self.chunks) if self.chunks else np.zeros((0, 2), np.int16)
        if a.shape[1] == 1:
            a = np.repeat(a, 2, axis=1)
        offset = int(round((self.start - origin) * AUDIO_RATE)) if self.start is not None else 0
        n = int(round(duration * AUDIO_RATE))
        out = np.zeros((n, 2), np.int16)
        src0 = max(0, -offset)
        dst0 = max(0, offset)
        m = max(0, min(n - dst0, a.shape[0] - src0))
        out[dst0 : dst0 + m] = a[src0 : src0 + m]
        return out


def _stream_duration(stream: Any, container: Any) -> Fraction | None:
    if stream.duration is not None and stream.time_base is not None:
        return stream.duration * stream.time_base
    if container.duration is not None:
        return Fraction(container.duration, 1_000_000)
    return None


# --------------------------------------------------------------------------- one video


def ingest_video(source: str | Path, out_root: str | Path, seq: str | None = None,
                 options: IngestOptions | None = None, overwrite: bool = False) -> IngestResult:
    """Ingest one video into ``out_root/sequences/<seq>``; see the module docstring.

    Raises :class:`InputError` (naming the file) for a video that cannot be opened, has no video
    stream, has no decodable frame, fails to decode, or is truncated; nothing is left behind."""
    options = options or IngestOptions()
    source = Path(source)
    out_root = check_out_dir(out_root)
    seq = check_name(seq or sanitize_name(source.stem))
    paths = SequencePaths(out_root, seq)
    if paths.meta.is_file() and not overwrite:
        meta = read_meta(paths.meta)
        if meta.get("complete") and meta.get("source") == str(source.resolve()):
            return IngestResult(str(source), seq, "skipped", int(meta.get("frames", 0)), float(meta.get("duration", 0.0)), meta=meta)
        if meta.get("source") != str(source.resolve()):
            raise InputError(f"sequence {seq} already exists from another source ({meta.get('source')}); "
                             "rename the video or use another --out", paths.dir)
    _check_replaceable(paths)
    if not source.is_file():
        raise InputError("no such video file", source)
    tmp_parent = out_root / TMP_DIR
    remove_stale_scratch(tmp_parent, seq)
    tmp = make_scratch(tmp_parent, seq)  # makes the parent too
    try:
        meta = _decode_into(source, SequencePaths(tmp, seq), options)
        final = paths.dir
        final.parent.mkdir(parents=True, exist_ok=True)
        _check_replaceable(paths)
        if final.exists():  # moved aside first: a kill in between leaves no half-deleted sequence
            os.replace(final, tmp / "replaced")
        os.replace(tmp / "sequences" / seq, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            tmp_parent.rmdir()  # only succeeds when no other worker is using it
        except OSError:
            pass
    return IngestResult(str(source), seq, "done", meta["frames"], meta["duration"], meta=meta)


def _check_replaceable(paths: SequencePaths) -> None:
    """A sequence folder may be replaced only when xvo ingest wrote it (or it is empty)."""
    d = paths.dir
    if d.is_symlink() or (d.exists() and not d.is_dir()):
        raise InputError(f"sequence {paths.seq}: not a folder; refusing to replace it (use another --out)", d)
    if not d.is_dir() or not holds_files(d):
        return
    meta = read_meta(paths.meta) if paths.meta.is_file() else {}
    if meta.get("producer") != PRODUCER:
        raise InputError(f"sequence {paths.seq} exists and was not written by xvo ingest; refusing to replace it "
                         "(rename the video or use another --out)", d)


def make_scratch(tmp_parent: Path, seq: str, attempts: int = 20) -> Path:
    """A new scratch folder ``<seq>.<random>.part`` in ``tmp_parent``. A parallel worker that
    finishes removes the shared parent when it is empty, possibly between this worker's
    ``mkdir`` and ``mkdtemp``: then the parent is made again and the folder with it."""
    for attempt in range(attempts):
        tmp_parent.mkdir(parents=True, exist_ok=True)
        try:
            return Path(tempfile.mkdtemp(prefix=f"{seq}.", suffix=TMP_SUFFIX, dir=tmp_parent))
        except FileNotFoundError:
            if attempt == attempts - 1:
                raise
    raise AssertionError("unreachable")


def remove_stale_scratch(tmp_parent: Path, seq: str) -> list[Path]:
    """Remove the scratch folders a killed run left of ``seq`` in ``<out>/.ingest-tmp`` (one job
    writes a given sequence at a time, so any such folder is stale). Returns what was removed."""
    pattern = re.compile(rf"^{re.escape(seq)}\.[a-z0-9_]{{8}}({re.escape(TMP_SUFFIX)})?$")
    removed = []
    for p in tmp_parent.iterdir() if tmp_parent.is_dir() else ():
        if p.is_dir() and not p.is_symlink() and pattern.match(p.name):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def _checked_duration(source: Path, vstream, container, origin: Fraction, last_t: Fraction,
                      frame_dt: Fraction | None) -> tuple[Fraction, float]:
    """The decoded duration (last frame's time plus its duration) and how many seconds short of the
    declared one it ends (0.0 when not noticeably); a video cut off by more than the tolerance is
    an error."""
    if frame_dt is None or frame_dt <= 0:
        rate = vstream.average_rate or vstream.guessed_rate
        frame_dt = 1 / Fraction(rate) if rate else Fraction(0)
    duration = last_t - origin + frame_dt
    declared = _stream_duration(vstream, container)
    ended_early = 0.0
    if declared is not None and declared > 0:
        missing = declared - duration
        if missing > max(TRUNCATION_TOLERANCE_S, TRUNCATION_TOLERANCE_FRAC * float(declared)):
            raise InputError(f"truncated video: decoded {float(duration):.2f} s of the declared "
                             f"{float(declared):.2f} s", source)
        if missing > EARLY_END_FRAMES * frame_dt:  # usable, but the user should know
            ended_early = round(float(missing), 3)
    return duration, ended_early


class _FrameSampler:
    """Places decoded video frames on the clock and writes the one nearest each tick k / fps
    (:class:`~xvo.data.sampling.TickSelector`) as a JPEG, upright and resized; it keeps what the
    meta record needs (first time, sizes, rotation, frames decoded, the last frame's duration)."""

    def __init__(self, vstream, paths: SequencePaths, options: IngestOptions, fps: Fraction):
        self.vstream, self.paths, self.options = vstream, paths, options
        self.selector = TickSelector(fps)
        self.times: list[Fraction] = []
        self.prev: tuple[Any, Fraction] | None = None
        self.origin: Fraction | None = None
        self.last_t: Fraction | None = None
        self.frame_dt: Fraction | None = None
        self.src_size = self.out_size = None
        self.rot = 0
        self.n_decoded = 0

    def _write(self, frame: Any, t: Fraction) -> None:
        write_image(self.paths.image_dir / frame_name(len(self.times), ".jpg"), _frame_rgb(frame, self.out_size, self.rot),
                    jpeg_quality=self.options.jpeg_quality)
        self.times.append(t)

    def add(self, frame: Any) -> None:
        pts = frame.pts if frame.pts is not None else getattr(frame, "best_effort_timestamp", None)
        tb = frame.time_base or self.vstream.time_base
        if pts is None or tb is None:
            return  # no timestamp at all: cannot be placed on the clock
        t = pts * tb
        if self.origin is None:
            self.origin = t
            self.src_size = (frame.width, frame.height)
            self.rot = _rotation_ccw(self.vstream, frame)
            self.out_size = _output_size(frame.width, frame.height, self.options.max_side)
        self.n_decoded += 1
        if self.last_t is not None and t <= self.last_t:
            return  # out-of-order or duplicate timestamp
        if frame.duration:
            self.frame_dt = frame.duration * tb
        elif self.last_t is not None:
            self.frame_dt = t - self.last_t
        self.last_t = t
        for key in self.selector.push(self.n_decoded, t):
            if key == self.n_decoded:
                self._write(frame, t - self.origin)
            else:
                self._write(self.prev[0], self.prev[1] - self.origin)
        self.prev = (frame, t)


def _decode_into(source: Path, paths: SequencePaths, options: IngestOptions) -> dict[str, Any]:
    import av

    fps = as_fraction(options.fps)  # > 0: checked by IngestOptions
    try:
        container = av.open(str(source), metadata_errors="ignore")
    except (av.error.FFmpegError, UnicodeDecodeError) as e:
        raise InputError(f"cannot open video ({_reason(e)})", source) from None
    with container:
        if not container.streams.video:
            raise InputError("no video stream in the file", source)
        vstream = container.streams.video[0]
        vstream.thread_type = "AUTO"
        astream = container.streams.audio[0] if (options.audio and container.streams.audio) else None
        audio = _AudioCollector(astream, None) if astream is not None else None
        paths.image_dir.mkdir(parents=True, exist_ok=True)
        frames = _FrameSampler(vstream, paths, options, fps)
        streams = [vstream] + ([astream] if astream is not None else [])
        try:
            for packet in container.demux(*streams):
                for frame in packet.decode():
                    if packet.stream is astream:
                        audio.add(frame)
                    else:
                        frames.add(frame)
        except av.error.FFmpegError as e:
            raise InputError(f"corrupt video: decoding failed after {frames.n_decoded} frames ({_reason(e)})",
                             source) from None
        origin, times, rot, out_size = frames.origin, frames.times, frames.rot, frames.out_size
        if origin is None or not times:
            raise InputError("corrupt or empty video: no decodable frame", source)
        duration, ended_early = _checked_duration(source, vstream, container, origin, frames.last_t, frames.frame_dt)
        write_times(paths.times, np.array([float(t) for t in times]))
        has_audio = audio is not None and audio.start is not None
        peak = None
        if has_audio:
            samples = audio.finish(origin, duration)  # int16
            peak = float(np.abs(samples.astype(np.int32)).max()) / 32768.0 if samples.size else 0.0
            write_audio(paths.audio, samples)
        ow, oh = out_size if rot in (0, 180) else out_size[::-1]
        meta = _video_meta(source, vstream, astream, audio, fps, duration, ended_early, times, frames.n_decoded,
                           frames.src_size, (ow, oh), rot, has_audio, peak)
        write_meta(paths.meta, meta)
        return meta


def _video_meta(source: Path, vstream, astream, audio, fps: Fraction, duration: Fraction, ended_early: float,
                times: list, n_decoded: int, src_size, out_wh: tuple[int, int], rot: int, has_audio: bool,
                peak: float | None) -> dict[str, Any]:
    """The sequence's meta.json record of an ingested video."""
    rate = vstream.average_rate or vstream.guessed_rate
    ow, oh = out_wh
    return {
        "source": str(source.resolve()),
        "producer": PRODUCER,
        "version": __version__,
        "duration": round(float(duration), 6),
        "ended_early_s": ended_early,
        "frames": len(times),
        "fps": float(fps),
        "frame_selection": "nearest frame to each tick k/fps; true timestamps kept",
        "source_fps": float(rate) if rate else None,
        "source_frames": n_decoded,
        "source_resolution": list(src_size),
        "resolution": [ow, oh],
        "rotation": rot,
        "video_codec": vstream.codec_context.name,
        "audio": bool(has_audio),
        "audio_rate": AUDIO_RATE if has_audio else None,
        "audio_channels": 2 if has_audio else None,
        "audio_duration": round(float(duration), 6) if has_audio else None,
        "source_audio_rate": int(astream.rate) if has_audio and astream.rate else None,
        "source_audio_channels": audio.source_channels if has_audio else None,
        "audio_peak": round(peak, 6) if peak is not None else None,
        "audio_silent": bool(peak is not None and peak < SILENT_PEAK),
        "complete": True,
    }


def _reason(e: BaseException) -> str:
    msg = getattr(e, "strerror", None) or str(e)
    return msg.split(": '")[0] if msg else type(e).__name__


# --------------------------------------------------------------------------- many videos


def _ingest_one(args: tuple[str, str, str, dict[str, Any], bool]) -> IngestResult:
    source, out_root, seq, opts, overwrite = args
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass
    try:
        return ingest_video(source, out_root, seq, IngestOptions(**opts), overwrite)
    except InputError as e:
        return IngestResult(source, seq, "failed", error=str(e))


def ingest_many(inputs: Iterable[str | Path], out_root: str | Path, options: IngestOptions | None = None,
                workers: int = 1, overwrite: bool = False, progress: bool = True) -> list[IngestResult]:
    """Ingest every video in ``inputs`` (files or folders); resumable, parallel, with a progress bar.

    A failed video does not stop the others: its result has ``status == 'failed'`` and the error."""
    from tqdm import tqdm

    options = options or IngestOptions()
    check_out_dir(out_root)
    sources = find_videos(inputs)
    if not sources:
        raise InputError("no video files found in the given inputs")
    names = sequence_names(sources)
    jobs = [(str(s), str(out_root), n, asdict(options), overwrite) for s, n in zip(sources, names, strict=True)]
    results: list[IngestResult] = []
    bar = tqdm(total=len(jobs), unit="video", disable=not progress, desc="ingest")
    if workers <= 1 or len(jobs) == 1:
        for job in jobs:
            results.append(_ingest_one(job))
            bar.update()
    else:
        # spawn, not fork: a forked child of a process that ran FFmpeg/OpenMP threads can deadlock
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_ingest_one, job) for job in jobs]
            for fut in as_completed(futures):
                results.append(fut.result())
                bar.update()
    bar.close()
    order = {n: i for i, n in enumerate(names)}
    results.sort(key=lambda r: order[r.seq])
    return results
