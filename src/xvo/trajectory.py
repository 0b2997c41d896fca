"""Trajectory files: KITTI (12 numbers a line) and TUM (``t tx ty tz qx qy qz qw``).

Readers validate as they parse and raise :class:`xvo.errors.InputError` naming the file
and the line: wrong column count, text that is not a number, NaN/inf, a rotation that
is not orthonormal, an empty file. Writers are atomic. A KITTI file gets timestamps from a
times file (one time in seconds per line, KITTI's ``times.txt``) with
``read_trajectory(path, times=...)``; :func:`orthonormalize` projects the rotations of
poses read from a file (6-9 digits) onto exact rotations, the same way a TUM copy stores them.

>>> import numpy as np, tempfile, pathlib
>>> p = pathlib.Path(tempfile.mkdtemp()) / "traj.txt"
>>> write_kitti(p, np.eye(4)[None].repeat(3, 0))
>>> read_kitti(p).shape
(3, 4, 4)
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .errors import InputError
from .fileio import atomic_path, read_text
from .geometry import quaternion_to_rotation, rotation_to_quaternion

ORTHONORMAL_TOL = 1e-3
"""Largest |R^T R - I| accepted: files store 6-9 significant digits, errors near 1e-6."""

Format = Literal["kitti", "tum"]


@dataclass
class Trajectory:
    """Absolute camera-to-world poses (N, 4, 4), float64, with optional timestamps (N,)."""

    poses: np.ndarray
    timestamps: np.ndarray | None = None
    path: str | None = None

    def __len__(self) -> int:
        return len(self.poses)


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise InputError("no such file", path) from None
    except IsADirectoryError:
        raise InputError("is a directory, expected a trajectory file", path) from None
    except UnicodeDecodeError:
        raise InputError("not a text file", path) from None


def _numeric_lines(text: str, path: Path) -> tuple[list[int], list[list[str]]]:
    """Line numbers (1-based) and whitespace-split fields of non-blank, non-comment lines."""
    numbers, fields = [], []
    for i, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        numbers.append(i)
        fields.append(stripped.replace(",", " ").split())
    if not fields:
        raise InputError("empty file: no poses", path)
    return numbers, fields


def _data_line_numbers(text: str) -> list[int]:
    return [i for i, line in enumerate(text.splitlines(), 1) if line.strip() and not line.strip().startswith("#")]


def _parse_table(path: Path, ncols: int, what: str, text: str | None = None) -> tuple[np.ndarray, _LazyLines]:
    """Parse into an (N, ncols) float64 table; every problem names its line.

    The common case (a well-formed file) goes through NumPy's C parser; only a file
    that fails it is parsed line by line, to say which line is wrong. ``text``: the
    file's text if already read."""
    text = _read_text(path) if text is None else text
    table = None
    if "," not in text:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # loadtxt warns on empty input
                table = np.loadtxt(io.StringIO(text), ndmin=2, comments="#", dtype=np.float64)
        except ValueError:
            table = None
    if table is None or table.shape[0] == 0 or table.shape[1] != ncols:
        table = _parse_table_slowly(text, path, ncols, what)
    bad = ~np.isfinite(table).all(1)
    if bad.any():
        raise InputError("NaN or infinite value", path, _data_line_numbers(text)[int(np.argmax(bad))])
    return table, _LazyLines(text)


class _LazyLines:
    """Line numbers of the data lines, computed only when an error needs one."""

    def __init__(self, text: str):
        self._text = text
        self._lines: list[int] | None = None

    def __getitem__(self, i: int) -> int:
        if self._lines is None:
            self._lines = _data_line_numbers(self._text)
        return self._lines[i]


def _parse_table_slowly(text: str, path: Path, ncols: int, what: str) -> np.ndarray:
    line_numbers, fields = _numeric_lines(text, path)
    for ln, f in zip(line_numbers, fields, strict=True):
        if len(f) != ncols:
            raise InputError(f"expected {ncols} numbers ({what}), found {len(f)}", path, ln)
    try:
        return np.array(fields, dtype=np.float64)
    except ValueError:
        for ln, f in zip(line_numbers, fields, strict=True):
            for tok in f:
                try:
                    float(tok)
                except ValueError:
                    raise InputError(f"not a number: {tok!r}", path, ln) from None
        raise


def rotation_defects(R: np.ndarray, tol: float = ORTHONORMAL_TOL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rotation check: (bad, err, det) of matrices (N, 3, 3), each (N,).

    err = max |R^T R - I| and det = det R, elementwise (no per-matrix LAPACK call);
    bad = err > tol or det <= 0 (not a proper rotation to the digits a file stores).

    >>> bad, err, det = rotation_defects(np.stack([np.eye(3), np.diag([1.0, 1.0, -1.0])]))
    >>> bad.tolist(), err.tolist(), det.tolist()
    ([False, True], [0.0, 0.0], [1.0, -1.0])
    """
    c = [R[:, :, k] for k in range(3)]  # columns (N, 3)
    err = np.zeros(len(R))
    for a in range(3):
        for b in range(a, 3):
            d = (c[a] * c[b]).sum(1) - (1.0 if a == b else 0.0)
            np.maximum(err, np.abs(d), out=err)
    det = (c[0] * np.cross(c[1], c[2])).sum(1)
    return (err > tol) | (det <= 0), err, det


def _check_rotations(R: np.ndarray, path: Path, line_numbers: _LazyLines) -> None:
    bad, err, det = rotation_defects(R)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(
            f"rotation is not orthonormal (max |R^T R - I| = {err[i]:.3g}, det = {det[i]:.4f}; "
            f"tolerance {ORTHONORMAL_TOL:g})",
            path,
            line_numbers[i],
        )


def read_kitti(path: str | Path, _text: str | None = None) -> np.ndarray:
    """Read a KITTI pose file -> (N, 4, 4) float64 camera-to-world poses."""
    path = Path(path)
    table, lines = _parse_table(path, 12, "a row-major 3x4 pose", _text)
    n = len(table)
    T = np.zeros((n, 4, 4))
    T[:, :3, :] = table.reshape(n, 3, 4)
    T[:, 3, 3] = 1.0
    _check_rotations(T[:, :3, :3], path, lines)
    return T


def read_tum(path: str | Path, _text: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file -> timestamps (N,), poses (N, 4, 4) float64; timestamps must strictly increase."""
    path = Path(path)
    table, lines = _parse_table(path, 8, "timestamp tx ty tz qx qy qz qw", _text)
    q = table[:, 4:8]
    qn = np.linalg.norm(q, axis=1)
    bad = np.abs(qn - 1.0) > 1e-2
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"quaternion is not unit length (|q| = {qn[i]:.4f})", path, lines[i])
    # Association assumes strictly increasing stamps: an unsorted or repeated one would pair wrongly.
    bad_t = np.nonzero(np.diff(table[:, 0]) <= 0)[0]
    if bad_t.size:
        i = int(bad_t[0]) + 1
        a, b = float(table[i - 1, 0]), float(table[i, 0])
        what = "duplicate" if a == b else "decreasing"
        raise InputError(f"timestamps not strictly increasing ({what}: {a!r} then {b!r})", path, lines[i])
    n = len(table)
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = quaternion_to_rotation(q)
    T[:, :3, 3] = table[:, 1:4]
    T[:, 3, 3] = 1.0
    return table[:, 0].copy(), T


def _detect(text: str, path: Path) -> Format:
    pos, ln = 0, 0
    while pos <= len(text):  # the first data line decides; no need to split the whole file
        end = text.find("\n", pos)
        end = len(text) if end < 0 else end
        ln += 1
        stripped = text[pos:end].strip()
        if stripped and not stripped.startswith("#"):
            n = len(stripped.replace(",", " ").split())
            if n == 12:
                return "kitti"
            if n == 8:
                return "tum"
            raise InputError(f"cannot tell the format: {n} numbers (KITTI has 12, TUM has 8)", path, ln)
        pos = end + 1
    raise InputError("empty file: no poses", path)


def detect_format(path: str | Path) -> Format:
    """'kitti' or 'tum' from the column count of the first data line."""
    path = Path(path)
    return _detect(_read_text(path), path)


def read_times(path: str | Path) -> np.ndarray:
    """A times file (KITTI ``times.txt``: one time in seconds per line) -> (N,) float64.

    Times must be finite and strictly increasing; errors name the file and line."""
    path = Path(path)
    if not path.is_file():
        raise InputError("missing times.txt", path)
    values = []
    for i, line in enumerate(read_text(path, "times.txt").splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        try:
            v = float(s.split()[0])
        except ValueError:
            raise InputError(f"not a time in seconds: {s!r}", path, i) from None
        if not np.isfinite(v):
            raise InputError("NaN or infinite time", path, i)
        values.append(v)
    if not values:
        raise InputError("empty times.txt", path)
    t = np.array(values)
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise InputError(f"times not strictly increasing at frame {i} ({t[i - 1]} then {t[i]})", path, i + 1)
    return t


def read_trajectory(
    path: str | Path, fmt: Format | Literal["auto"] = "auto", times: str | Path | None = None
) -> Trajectory:
    """Read a KITTI or TUM trajectory (``fmt='auto'`` detects it from the column count).

    ``times``: a times file giving a KITTI trajectory one timestamp per pose (for TUM it
    replaces the file's own timestamps); its line count must equal the pose count."""
    path = Path(path)
    text = None
    if fmt == "auto":
        text = _read_text(path)
        fmt = _detect(text, path)
    if fmt == "kitti":
        traj = Trajectory(read_kitti(path, text), None, str(path))
    elif fmt == "tum":
        t, T = read_tum(path, text)
        traj = Trajectory(T, t, str(path))
    else:
        raise InputError(f"unknown trajectory format {fmt!r} (expected kitti or tum)")
    if times is not None:
        t = read_times(times)
        if len(t) != len(traj):
            raise InputError(f"times file has {len(t)} times for the {len(traj)} poses of {path}", times)
        traj.timestamps = t
    return traj


def orthonormalize(poses: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) with each rotation replaced by the exact rotation of its unit quaternion.

    A rotation read from a KITTI file is orthonormal to its 6-9 printed digits only; its
    unit quaternion (Shepperd's method, as a TUM file stores it: the same as
    ``quaternion_to_rotation(rotation_to_quaternion(R))``, computed elementwise) gives the
    nearest exact rotation to first order. Exact rotations change only by rounding
    (~1e-16), so a KITTI and a TUM copy of a trajectory give the same metrics."""
    out = np.array(poses, dtype=np.float64, copy=True)
    R = out[:, :3, :3]
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = m00 + m11 + m22
    k = np.stack([tr, m00, m11, m22], 1).argmax(1)
    d21, d02, d10 = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    s01, s02, s12 = R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]
    # 4 q_c q for the largest component c, as (x, y, z, w); only the direction matters
    x = np.select([k == 0, k == 1, k == 2], [d21, 1 + m00 - m11 - m22, s01], s02)
    y = np.select([k == 0, k == 1, k == 2], [d02, s01, 1 - m00 + m11 - m22], s12)
    z = np.select([k == 0, k == 1, k == 2], [d10, s02, s12], 1 - m00 - m11 + m22)
    w = np.select([k == 0, k == 1, k == 2], [1 + tr, d21, d02], d10)
    norm = np.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def _check_poses(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"poses must be (N, 4, 4) or (N, 3, 4), got {poses.shape}")
    return poses


def _format_rows(table: np.ndarray) -> str:
    # repr of a Python float is the shortest text that reads back to the same float64:
    # files round-trip exactly and stay as short as the numbers allow.
    return "".join(" ".join(map(repr, row)) + "\n" for row in table.tolist())


def write_kitti(path: str | Path, poses: np.ndarray) -> None:
    """Write (N, 4, 4) or (N, 3, 4) poses as a KITTI file (atomically); reads back bit-exact."""
    poses = _check_poses(poses)
    with atomic_path(path) as tmp:
        tmp.write_text(_format_rows(poses[:, :3, :4].reshape(len(poses), 12)))


def write_tum(path: str | Path, timestamps: np.ndarray, poses: np.ndarray) -> None:
    """Write timestamps (N,) and poses (N, 4, 4) as a TUM file (atomically)."""
    poses = _check_poses(poses)
    timestamps = np.asarray(timestamps, dtype=np.float64)
    if timestamps.shape != (len(poses),):
        raise ValueError(f"need one timestamp per pose: {timestamps.shape} vs {len(poses)} poses")
    q = rotation_to_quaternion(poses[:, :3, :3])
    table = np.concatenate([timestamps[:, None], poses[:, :3, 3], q], 1)
    with atomic_path(path) as tmp:
        tmp.write_text(_format_rows(table))


def write_trajectory(
    path: str | Path, poses: np.ndarray, fmt: Format = "kitti", timestamps: np.ndarray | None = None
) -> None:
    """Write in the given format; TUM without timestamps uses the frame index times 0.1 s."""
    if fmt == "kitti":
        write_kitti(path, poses)
    elif fmt == "tum":
        if timestamps is None:
            timestamps = np.arange(len(poses)) * 0.1
        write_tum(path, timestamps, poses)
    else:
        raise InputError(f"unknown trajectory format {fmt!r} (expected kitti or tum)")
