"""KITTI / TUM trajectory files: round trips, real files, and every malformed input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from realdata import shared_file
from xvo.errors import InputError
from xvo.geometry import make_pose
from xvo.trajectory import (
    detect_format,
    read_kitti,
    read_trajectory,
    read_tum,
    write_kitti,
    write_trajectory,
    write_tum,
)


def _poses(n: int = 10, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_pose(Rotation.random(n, random_state=seed).as_matrix(), rng.normal(size=(n, 3)) * 10)


def test_kitti_round_trip(tmp_path):
    T = _poses()
    write_kitti(tmp_path / "a.txt", T)
    np.testing.assert_allclose(read_kitti(tmp_path / "a.txt"), T, atol=1e-8)
    assert detect_format(tmp_path / "a.txt") == "kitti"


def test_tum_round_trip(tmp_path):
    T = _poses()
    t = np.arange(10) * 0.1 + 1e9
    write_tum(tmp_path / "a.tum", t, T)
    t2, T2 = read_tum(tmp_path / "a.tum")
    np.testing.assert_allclose(t2, t, atol=1e-6)
    np.testing.assert_allclose(T2, T, atol=1e-8)
    traj = read_trajectory(tmp_path / "a.tum")
    assert traj.timestamps is not None and len(traj) == 10


def test_kitti_to_tum_and_back_preserves_poses(tmp_path):
    T = _poses(50, seed=3)
    write_trajectory(tmp_path / "a.txt", T, "tum")
    back = read_trajectory(tmp_path / "a.txt", "tum")
    write_trajectory(tmp_path / "b.txt", back.poses, "kitti")
    np.testing.assert_allclose(read_kitti(tmp_path / "b.txt"), T, atol=1e-8)


def test_real_kitti_ground_truth_reads():
    p = shared_file("trajectories/kitti/00.txt")
    T = read_kitti(p)
    assert T.shape == (4541, 4, 4)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-6)


def test_comments_and_blank_lines_are_skipped(tmp_path):
    p = tmp_path / "c.txt"
    p.write_text("# a comment\n" + " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"]) + "\n\n")
    assert read_kitti(p).shape == (1, 4, 4)


IDENTITY = "1 0 0 0 0 1 0 0 0 0 1 0"


@pytest.mark.parametrize(
    "content, message, line",
    [
        (IDENTITY + "\n1 0 0 0 0 1 0 0 0 0 1\n", "expected 12 numbers", 2),
        (IDENTITY + "\n1 0 0 x 0 1 0 0 0 0 1 0\n", "not a number: 'x'", 2),
        (IDENTITY + "\n" + IDENTITY + "\n1 0 0 nan 0 1 0 0 0 0 1 0\n", "NaN or infinite", 3),
        ("1 0 0 inf 0 1 0 0 0 0 1 0\n", "NaN or infinite", 1),
        (IDENTITY + "\n2 0 0 0 0 1 0 0 0 0 1 0\n", "not orthonormal", 2),
        ("-1 0 0 0 0 1 0 0 0 0 1 0\n", "not orthonormal", 1),  # a reflection, det = -1
        ("", "empty file", None),
        ("# only a comment\n\n", "empty file", None),
    ],
    ids=["columns", "non-numeric", "nan", "inf", "not-orthonormal", "reflection", "empty", "comments-only"],
)
def test_malformed_kitti_names_file_and_line(tmp_path, content, message, line):
    p = tmp_path / "bad.txt"
    p.write_text(content)
    with pytest.raises(InputError) as e:
        read_kitti(p)
    text = str(e.value)
    assert message in text
    assert text.startswith(str(p) + (f":{line}:" if line else ":"))
    assert e.value.line == line


def test_malformed_tum(tmp_path):
    p = tmp_path / "bad.tum"
    p.write_text("0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 2\n")
    with pytest.raises(InputError, match=r"bad.tum:2: quaternion is not unit"):
        read_tum(p)
    p.write_text("0 0 0 0 0 0 0\n")
    with pytest.raises(InputError, match=r"bad.tum:1: expected 8 numbers"):
        read_tum(p)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_kitti(tmp_path / "nope.txt")
    with pytest.raises(InputError, match="is a directory"):
        read_kitti(tmp_path)


def test_detect_format_rejects_other_column_counts(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("1 2 3\n")
    with pytest.raises(InputError, match="cannot tell the format"):
        detect_format(p)


def test_write_is_atomic_and_leaves_no_temp_files(tmp_path):
    write_kitti(tmp_path / "a.txt", _poses(3))
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_kitti_and_tum_writers_round_trip_float64_exactly(tmp_path):
    """Regression: the writers used %.9e, which loses the last digits of float64 poses."""
    T = _poses(20, seed=9)
    write_kitti(tmp_path / "a.txt", T)
    np.testing.assert_array_equal(read_kitti(tmp_path / "a.txt")[:, :3], T[:, :3])
    t = np.arange(20) * 0.1 + 1.7e9
    write_tum(tmp_path / "a.tum", t, T)
    t2, _ = read_tum(tmp_path / "a.tum")
    np.testing.assert_array_equal(t2, t)
