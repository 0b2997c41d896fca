"""The common on-disk sequence layout (docs/layout.md): the one reader and writer.

Every producer (``xvo synth``, ``xvo convert``, ``xvo ingest``, pseudo-labelling) writes
through this module and every consumer (datasets, training, evaluation) reads through it::

    <root>/sequences/<seq>/image_2/000000.png   RGB frames (PNG, or JPEG for ingested video)
                          times.txt             seconds, one per frame, strictly increasing
                          calib.txt             optional, "P2: 12 numbers"
                          audio.wav             optional, stereo 44.1 kHz 16-bit PCM
                          mask/000000.png       optional, uint8 ids: 0 bg, 1 vehicle, 2 pedestrian, 255 unknown
                          depth/000000.png      optional, uint16 metres * 256, 0 = invalid
                          flow/000000.png       optional, KITTI flow: forward flow i -> i+1
                          meta.json             source, rates, resolution, audio, producer, version
    <root>/poses/<seq>.txt                      optional, KITTI absolute poses, one per frame
    <root>/pseudo/<seq>/...                     pseudo-labels

Absent optional parts mean "no label", never "zero label". All writers are atomic.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .constants import AUDIO_RATE
from .errors import InputError, MissingFileError
from .fileio import atomic_path, read_json, read_text, write_json_atomic, write_text_atomic
from .trajectory import read_kitti, read_times, write_kitti

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
MASK_BACKGROUND, MASK_VEHICLE, MASK_PEDESTRIAN, MASK_UNKNOWN = 0, 1, 2, 255
DEPTH_SCALE = 256.0
FLOW_SCALE = 64.0
FLOW_OFFSET = 2**15
_FRAME_RE = re.compile(r"^(\d{6})\.(png|jpg|jpeg)$", re.IGNORECASE)
MAX_NAME_BYTES = 200


def name_problem(name: object) -> str | None:
    """Why ``name`` cannot be a sequence (or other single folder) name, or None when it can.

    A name is one path component: not empty, not ``.`` or ``..``, no ``/`` or ``\\``, no NUL or
    other control character, not starting with ``.`` (hidden; the temporary files of atomic
    writes and ``.ingest-tmp`` start with one), at most 200 bytes of UTF-8."""
    if not isinstance(name, str):
        return f"a name must be a string, got {type(name).__name__}"
    if name == "":
        return "empty name"
    if name in (".", ".."):
        return f"{name!r} is not a folder name"
    if "/" in name or "\\" in name:
        return "contains a path separator"
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        return "contains a control character"
    if name.startswith("."):
        return "starts with '.'"
    if name != name.strip():
        return "starts or ends with white space"
    if len(name.encode("utf-8", "surrogateescape")) > MAX_NAME_BYTES:
        return f"longer than {MAX_NAME_BYTES} bytes"
    return None


def check_name(name: object, what: str = "sequence name", path: str | Path | None = None,
               line: int | None = None) -> str:
    """Return ``name`` when it is a safe single folder name (:func:`name_problem`), else raise
    :class:`InputError` naming ``path`` (the file the name came from) and ``line``.

    >>> check_name("scene-0061")
    'scene-0061'
    >>> check_name("../../victim", "scene name", "scene.json")
    Traceback (most recent call last):
    ...
    xvo.errors.InputError: scene.json: scene name '../../victim' cannot be used as a folder name (contains a path separator)
    """
    problem = name_problem(name)
    if problem is not None:
        raise InputError(f"{what} {name!r} cannot be used as a folder name ({problem})", path, line)
    return name  # type: ignore[return-value]


def frame_name(index: int, ext: str = ".png") -> str:
    """Zero-padded frame file name: ``frame_name(7) == '000007.png'``."""
    return f"{index:06d}{ext}"


@dataclass(frozen=True)
class SequencePaths:
    """Where each part of sequence ``seq`` of dataset ``root`` lives."""

    root: Path
    seq: str

    def __post_init__(self) -> None:
        check_name(self.seq)  # nothing is ever read or written outside <root>/sequences/<seq>

    @property
    def dir(self) -> Path:
        return self.root / "sequences" / self.seq

    @property
    def image_dir(self) -> Path:
        return self.dir / "image_2"

    @property
    def times(self) -> Path:
        return self.dir / "times.txt"

    @property
    def calib(self) -> Path:
        return self.dir / "calib.txt"

    @property
    def audio(self) -> Path:
        return self.dir / "audio.wav"

    @property
    def mask_dir(self) -> Path:
        return self.dir / "mask"

    @property
    def depth_dir(self) -> Path:
        return self.dir / "depth"

    @property
    def flow_dir(self) -> Path:
        return self.dir / "flow"

    @property
    def meta(self) -> Path:
        return self.dir / "meta.json"

    @property
    def poses(self) -> Path:
        return self.root / "poses" / f"{self.seq}.txt"

    @property
    def pseudo_dir(self) -> Path:
        return self.root / "pseudo" / self.seq


# --------------------------------------------------------------------------- images and dense labels


def _cv2():
    import cv2

    return cv2


def _png_params(compression: int | None, png_filter: int | None = None) -> list[int]:
    """cv2.imencode parameters: zlib level 0-9 and a row filter (a cv2.IMWRITE_PNG_FILTER_*
    value); None leaves OpenCV's default."""
    cv2 = _cv2()
    params = []
    if compression is not None:
        if not 0 <= int(compression) <= 9:
            raise ValueError(f"PNG compression must be in 0..9, got {compression}")
        params += [cv2.IMWRITE_PNG_COMPRESSION, int(compression)]
    if png_filter is not None and hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV >= 4.10
        params += [cv2.IMWRITE_PNG_FILTER, int(png_filter)]
    return params


def _write_encoded(path: str | Path, ext: str, img: np.ndarray, params: list[int]) -> None:
    """Encode ``img`` (OpenCV channel order) as ``ext`` and write it atomically; a failed encode
    (cv2.imencode returns ok=False rather than raising) is an OSError naming the file."""
    ok, buf = _cv2().imencode(ext, img, params)
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode a {img.dtype} {img.shape} image as {ext}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def write_image(path: str | Path, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write an RGB uint8 image (H, W, 3) as PNG or JPEG (by extension), atomically."""
    cv2 = _cv2()
    path = Path(path)
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected uint8 (H, W, 3) RGB, got {rgb.dtype} {rgb.shape}")
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
    _write_encoded(path, path.suffix, rgb[:, :, ::-1], params)


def _imread(path: Path, flags: int) -> np.ndarray:
    cv2 = _cv2()
    if not path.is_file():
        raise InputError("missing file", path)
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise InputError("unreadable or corrupt image", path)
    return img


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file -> RGB uint8 (H, W, 3). Grey images are replicated to 3 channels."""
    cv2 = _cv2()
    img = _imread(Path(path), cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)  # several times faster than a strided NumPy copy


def write_depth(path: str | Path, depth_m: np.ndarray, png_compression: int | None = None,
                png_filter: int | None = None) -> None:
    """Depth in metres (H, W) -> KITTI uint16 PNG (metres * 256; 0 = invalid, incl. NaN/inf/<=0).
    ``png_compression`` (zlib 0-9) and ``png_filter`` (cv2.IMWRITE_PNG_FILTER_*), here and in
    :func:`write_flow` / :func:`write_mask`, trade file size for speed; None: OpenCV's default."""
    d = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    q = np.where(valid, np.clip(np.round(d * DEPTH_SCALE), 1, 65535), 0).astype(np.uint16)
    _write_encoded(path, ".png", q, _png_params(png_compression, png_filter))


def read_depth(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """KITTI depth PNG -> depth in metres (H, W) float32 and valid mask (H, W) bool."""
    cv2 = _cv2()
    raw = _imread(Path(path), cv2.IMREAD_UNCHANGED)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise InputError(f"expected a single-channel uint16 depth PNG, got {raw.dtype} {raw.shape}", path)
    valid = raw > 0
    return (raw.astype(np.float32) / DEPTH_SCALE), valid


def write_flow(path: str | Path, flow: np.ndarray, valid: np.ndarray | None = None,
               png_compression: int | None = None, png_filter: int | None = None) -> None:
    """Flow (H, W, 2) in pixels (u right, v down) -> KITTI flow PNG (uint16 RGB, B = valid)."""
    f = np.asarray(flow, dtype=np.float64)
    ok_px = np.isfinite(f).all(-1)
    if valid is not None:
        ok_px &= np.asarray(valid, bool)
    enc = np.clip(np.round(np.nan_to_num(f) * FLOW_SCALE + FLOW_OFFSET), 0, 65535).astype(np.uint16)
    rgb = np.dstack([enc[..., 0], enc[..., 1], ok_px.astype(np.uint16)])
    rgb[~ok_px, :2] = 0
    _write_encoded(path, ".png", rgb[:, :, ::-1], _png_params(png_compression, png_filter))


def read_flow(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """KITTI flow PNG -> flow (H, W, 2) float32 pixels and valid mask (H, W) bool."""
    cv2 = _cv2()
    raw = _imread(Path(path), cv2.IMREAD_UNCHANGED)
    if raw.dtype != np.uint16 or raw.ndim != 3 or raw.shape[2] != 3:
        raise InputError(f"expected a uint16 3-channel KITTI flow PNG, got {raw.dtype} {raw.shape}", path)
    rgb = raw[:, :, ::-1]
    flow = (rgb[:, :, :2].astype(np.float32) - FLOW_OFFSET) / FLOW_SCALE
    valid = rgb[:, :, 2] > 0
    flow[~valid] = 0.0
    return flow, valid


def write_mask(path: str | Path, mask: np.ndarray, png_compression: int | None = None,
               png_filter: int | None = None) -> None:
    """Class-id mask (H, W) uint8 (0 bg, 1 vehicle, 2 pedestrian, 255 unknown) -> PNG."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be (H, W), got {m.shape}")
    _write_encoded(path, ".png", m.astype(np.uint8), _png_params(png_compression, png_filter))


def read_mask(path: str | Path) -> np.ndarray:
    """Mask PNG -> class ids (H, W) uint8."""
    cv2 = _cv2()
    m = _imread(Path(path), cv2.IMREAD_UNCHANGED)
    if m.ndim != 2 or m.dtype != np.uint8:
        raise InputError(f"expected a single-channel uint8 mask PNG, got {m.dtype} {m.shape}", path)
    return m


# --------------------------------------------------------------------------- text files and audio


def write_times(path: str | Path, times: np.ndarray) -> None:
    times = np.asarray(times, dtype=np.float64)
    write_text_atomic(path, "".join(f"{t:.6f}\n" for t in times))


def write_calib(path: str | Path, K: np.ndarray) -> None:
    """Intrinsics K (3, 3) -> KITTI-style calib.txt with ``P2: 12 numbers`` (P2 = [K | 0])."""
    P = np.zeros((3, 4))
    P[:, :3] = K
    write_text_atomic(path, "P2: " + " ".join(f"{v:.12e}" for v in P.ravel()) + "\n")


def read_calib(path: str | Path) -> np.ndarray:
    """calib.txt -> K (3, 3) from the P2 line (or P0 when there is no P2).

    Every non-blank line must be ``KEY: numbers`` (finite); a ``P<k>`` line holds 12 numbers and
    its K must look like intrinsics (fx, fy > 0, last row 0 0 1): errors name the file and line."""
    path = Path(path)
    rows: dict[str, tuple[np.ndarray, int]] = {}
    for i, line in enumerate(read_text(path, "calib.txt").splitlines(), 1):
        if not line.strip():
            continue
        if ":" not in line:
            raise InputError(f"expected 'KEY: numbers' (e.g. 'P2: 12 numbers'), got {line.strip()[:40]!r}", path, i)
        key, rest = line.split(":", 1)
        key = key.strip()
        try:
            vals = np.array(rest.split(), dtype=np.float64)
        except ValueError:
            raise InputError(f"not numbers after {key}:", path, i) from None
        if not np.isfinite(vals).all():
            raise InputError(f"{key}: NaN or infinite value", path, i)
        if re.fullmatch(r"P\d", key):
            if vals.size != 12:
                raise InputError(f"{key} needs 12 numbers, found {vals.size}", path, i)
            K = vals.reshape(3, 4)[:, :3]
            if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0):
                raise InputError(f"{key} is not a camera matrix (needs fx, fy > 0 and last row 0 0 1 | tz)", path, i)
        rows[key] = (vals, i)
    for key in ("P2", "P0"):
        if key in rows:
            return rows[key][0].reshape(3, 4)[:, :3].copy()
    raise InputError("no P2 (or P0) line", path)


def write_audio(path: str | Path, samples: np.ndarray, rate: int = AUDIO_RATE) -> None:
    """Audio (N, 2) float in [-1, 1] (or int16) -> 16-bit PCM WAV, atomically."""
    from scipy.io import wavfile

    a = np.asarray(samples)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"audio must be stereo (N, 2), got {a.shape}")
    if a.dtype != np.int16:
        a = np.clip(np.round(a.astype(np.float64) * 32767.0), -32768, 32767).astype(np.int16)
    with atomic_path(path) as tmp:
        wavfile.write(tmp, rate, a)


def pcm_to_float(a: np.ndarray) -> np.ndarray:
    """WAV sample array (int16, int32, uint8 or float) -> float32 in [-1, 1]."""
    if a.dtype == np.int16:
        return a.astype(np.float32) / 32768.0
    if a.dtype == np.int32:
        return a.astype(np.float32) / 2**31
    if a.dtype == np.uint8:
        return (a.astype(np.float32) - 128.0) / 128.0
    return a.astype(np.float32)


def read_audio(path: str | Path) -> tuple[np.ndarray, int]:
    """WAV -> float32 samples (N, 2) in [-1, 1] and the sample rate. Mono is duplicated."""
    from scipy.io import wavfile

    path = Path(path)
    if not path.is_file():
        raise InputError("missing audio file", path)
    try:
        rate, a = wavfile.read(path, mmap=False)
    except (ValueError, OSError) as e:
        raise InputError(f"unreadable WAV file ({e})", path) from None
    a = pcm_to_float(a)
    if a.ndim == 1:
        a = np.stack([a, a], 1)
    if a.shape[1] == 1:
        a = np.repeat(a, 2, 1)
    if a.shape[1] != 2:
        raise InputError(f"expected mono or stereo audio, found {a.shape[1]} channels", path)
    return a, int(rate)


def audio_window(times: np.ndarray, i: int, rate: int = AUDIO_RATE) -> tuple[int, int]:
    """Sample range [start, stop) of pair (i, i+1): round(times * rate) (docs/layout.md)."""
    return int(round(times[i] * rate)), int(round(times[i + 1] * rate))


def write_meta(path: str | Path, meta: dict[str, Any]) -> None:
    write_json_atomic(path, meta)


def read_meta(path: str | Path) -> dict[str, Any]:
    """meta.json -> dict; an unreadable file, invalid JSON or anything but an object is an
    :class:`InputError` naming the file."""
    return read_json(path, "meta.json", expect=dict)


# --------------------------------------------------------------------------- sequences


@dataclass
class SequenceInfo:
    """What a validated sequence holds."""

    paths: SequencePaths
    num_frames: int
    image_ext: str
    times: np.ndarray
    poses: np.ndarray | None = None
    has_audio: bool = False
    has_mask: bool = False
    has_depth: bool = False
    has_flow: bool = False
    has_calib: bool = False
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def seq(self) -> str:
        return self.paths.seq

    def frame_path(self, i: int) -> Path:
        return self.paths.image_dir / frame_name(i, self.image_ext)


def list_sequences(root: str | Path) -> list[str]:
    """Sequence names under ``root/sequences``, sorted."""
    d = Path(root) / "sequences"
    if not d.is_dir():
        raise MissingFileError(f"{d}: not a dataset root (expected a 'sequences/' folder)")
    try:
        return sorted(p.name for p in d.iterdir() if p.is_dir() and name_problem(p.name) is None)
    except PermissionError:
        raise InputError("cannot list sequences: permission denied", d) from None


def _frame_indices(folder: Path) -> tuple[list[int], str]:
    indices, exts = [], set()
    for p in folder.iterdir():
        m = _FRAME_RE.match(p.name)
        if m:
            indices.append(int(m.group(1)))
            exts.add("." + m.group(2).lower())
    if len(exts) > 1:
        raise InputError(f"mixed image formats {sorted(exts)}", folder)
    return sorted(indices), (exts.pop() if exts else ".png")


def _check_contiguous(indices: list[int], folder: Path, seq: str) -> None:
    for expect, got in enumerate(indices):
        if got != expect:
            raise InputError(f"sequence {seq}: frame {frame_name(expect)} is missing (frames must be contiguous from 000000)", folder)


def _check_label_dir(folder: Path, n: int, seq: str, what: str, expect_count: int) -> bool:
    if not folder.is_dir():
        return False
    idx, _ = _frame_indices(folder)
    _check_contiguous(idx, folder, seq)
    if len(idx) not in (expect_count, n):
        raise InputError(f"sequence {seq}: {len(idx)} {what} files for {n} frames", folder)
    return True


def read_sequence(root: str | Path, seq: str, require_poses: bool = False) -> SequenceInfo:
    """Validate sequence ``seq`` of dataset ``root`` and return what it holds.

    Raises :class:`InputError` naming the sequence and the first offending index when
    frames are not contiguous, times are not strictly increasing or not one per frame,
    or the pose file does not hold exactly one pose per frame."""
    paths = SequencePaths(Path(root), seq)
    if not paths.image_dir.is_dir():
        raise InputError(f"sequence {seq}: no image_2/ folder", paths.dir)
    indices, ext = _frame_indices(paths.image_dir)
    if not indices:
        raise InputError(f"sequence {seq}: no frames (expected 000000.png ...)", paths.image_dir)
    _check_contiguous(indices, paths.image_dir, seq)
    n = len(indices)
    times = read_times(paths.times)
    if len(times) != n:
        raise InputError(f"sequence {seq}: {len(times)} times for {n} frames", paths.times)
    poses = None
    if paths.poses.is_file():
        poses = read_kitti(paths.poses)
        if len(poses) != n:
            raise InputError(f"sequence {seq}: {len(poses)} poses for {n} frames (one per frame expected)", paths.poses)
    elif require_poses:
        raise InputError(f"sequence {seq}: no pose file (labelled data needs one)", paths.poses)
    meta = read_meta(paths.meta) if paths.meta.is_file() else {}
    has_calib = paths.calib.is_file()
    if has_calib:
        read_calib(paths.calib)  # garbage is an error here, not later in training
    return SequenceInfo(
        paths=paths,
        num_frames=n,
        image_ext=ext,
        times=times,
        poses=poses,
        # a track the camera recorded as digital silence carries no audio label (xvo ingest marks it)
        has_audio=paths.audio.is_file() and not meta.get("audio_silent", False),
        has_mask=_check_label_dir(paths.mask_dir, n, seq, "mask", n),
        has_depth=_check_label_dir(paths.depth_dir, n, seq, "depth", n),
        has_flow=_check_label_dir(paths.flow_dir, n, seq, "flow", n - 1),
        has_calib=has_calib,
        meta=meta,
    )


def write_poses(root: str | Path, seq: str, poses: np.ndarray) -> None:
    """Write the absolute poses of ``seq`` to ``root/poses/<seq>.txt``."""
    write_kitti(SequencePaths(Path(root), seq).poses, poses)
