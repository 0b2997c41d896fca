"""The common on-disk layout: every file kind round-trips, and broken sequences are named."""

from __future__ import annotations

import numpy as np
import pytest

from xvo import layout
from xvo.errors import InputError, MissingFileError


def _make_sequence(root, seq="00", n=4, h=12, w=16, poses=True, ext=".png"):
    rng = np.random.default_rng(0)
    p = layout.SequencePaths(root, seq)
    for i in range(n):
        layout.write_image(p.image_dir / layout.frame_name(i, ext), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    layout.write_times(p.times, np.arange(n) * 0.1)
    if poses:
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, 2, 3] = np.arange(n)
        layout.write_poses(root, seq, T)
    return p


def test_image_round_trip_png_is_lossless(tmp_path):
    img = np.random.default_rng(0).integers(0, 255, (7, 9, 3), dtype=np.uint8)
    layout.write_image(tmp_path / "a.png", img)
    np.testing.assert_array_equal(layout.read_image(tmp_path / "a.png"), img)


def test_image_channel_order_is_rgb(tmp_path):
    img = np.zeros((2, 2, 3), np.uint8)
    img[..., 0] = 255  # pure red
    layout.write_image(tmp_path / "r.jpg", img)
    back = layout.read_image(tmp_path / "r.jpg")
    assert back[..., 0].min() > 200 and back[..., 2].max() < 50


def test_depth_round_trip_quantised_to_1_over_256(tmp_path):
    d = np.array([[0.0, 1.0, 10.123], [np.nan, 250.5, -3.0]])
    layout.write_depth(tmp_path / "d.png", d)
    back, valid = layout.read_depth(tmp_path / "d.png")
    np.testing.assert_array_equal(valid, [[False, True, True], [False, True, False]])
    np.testing.assert_allclose(back[valid], d[valid], atol=0.5 / 256)


def test_flow_round_trip_kitti_format(tmp_path):
    rng = np.random.default_rng(1)
    f = rng.uniform(-200, 200, (5, 6, 2))
    valid = rng.random((5, 6)) > 0.3
    layout.write_flow(tmp_path / "f.png", f, valid)
    back, v = layout.read_flow(tmp_path / "f.png")
    np.testing.assert_array_equal(v, valid)
    np.testing.assert_allclose(back[v], f[v], atol=0.5 / 64)
    assert np.all(back[~v] == 0)


def test_flow_png_matches_kitti_devkit_encoding(tmp_path):
    import cv2

    layout.write_flow(tmp_path / "f.png", np.array([[[1.5, -2.0]]]))
    raw = cv2.imread(str(tmp_path / "f.png"), cv2.IMREAD_UNCHANGED)[:, :, ::-1]  # to RGB
    assert raw[0, 0].tolist() == [2**15 + 96, 2**15 - 128, 1]


@pytest.mark.parametrize("level, png_filter", [(0, None), (1, "IMWRITE_PNG_FILTER_UP"), (9, "IMWRITE_PNG_FILTER_PAETH"),
                                               (None, None)])
def test_png_speed_settings_keep_labels_lossless(tmp_path, level, png_filter):
    import cv2

    flt = getattr(cv2, png_filter, None) if png_filter else None
    rng = np.random.default_rng(2)
    d = rng.uniform(0.5, 200, (9, 13))
    f = rng.uniform(-100, 100, (9, 13, 2))
    m = rng.integers(0, 3, (9, 13)).astype(np.uint8)
    layout.write_depth(tmp_path / "d.png", d, png_compression=level, png_filter=flt)
    layout.write_flow(tmp_path / "f.png", f, png_compression=level, png_filter=flt)
    layout.write_mask(tmp_path / "m.png", m, png_compression=level, png_filter=flt)
    layout.write_depth(tmp_path / "d0.png", d)
    layout.write_flow(tmp_path / "f0.png", f)
    np.testing.assert_array_equal(layout.read_depth(tmp_path / "d.png")[0], layout.read_depth(tmp_path / "d0.png")[0])
    np.testing.assert_array_equal(layout.read_flow(tmp_path / "f.png")[0], layout.read_flow(tmp_path / "f0.png")[0])
    np.testing.assert_array_equal(layout.read_mask(tmp_path / "m.png"), m)


def test_png_compression_out_of_range_is_refused(tmp_path):
    with pytest.raises(ValueError, match="0..9"):
        layout.write_depth(tmp_path / "d.png", np.ones((2, 2)), png_compression=10)


@pytest.mark.parametrize(
    "write, data",
    [
        (layout.write_image, np.zeros((2, 2, 3), np.uint8)),
        (layout.write_depth, np.ones((2, 2))),
        (layout.write_flow, np.zeros((2, 2, 2))),
        (layout.write_mask, np.zeros((2, 2), np.uint8)),
    ],
)
def test_failed_encode_is_an_error_not_a_crash_later(tmp_path, monkeypatch, write, data):
    """Regression: three writers ignored cv2.imencode's ok flag (and wrote from buf=None)."""
    import cv2

    monkeypatch.setattr(cv2, "imencode", lambda *a, **k: (False, None))
    with pytest.raises(OSError, match=r"x\.png: OpenCV could not encode"):
        write(tmp_path / "x.png", data)
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_mask_and_audio_round_trip(tmp_path):
    m = np.array([[0, 1], [2, 255]], np.uint8)
    layout.write_mask(tmp_path / "m.png", m)
    np.testing.assert_array_equal(layout.read_mask(tmp_path / "m.png"), m)
    a = np.stack([np.sin(np.arange(1000) / 10), np.cos(np.arange(1000) / 10)], 1) * 0.5
    layout.write_audio(tmp_path / "a.wav", a)
    back, rate = layout.read_audio(tmp_path / "a.wav")
    assert rate == 44100 and back.shape == (1000, 2)
    np.testing.assert_allclose(back, a, atol=1e-4)


def test_calib_round_trip_and_errors(tmp_path):
    K = np.array([[718.856, 0, 607.19], [0, 718.856, 185.2], [0, 0, 1]])
    layout.write_calib(tmp_path / "calib.txt", K)
    np.testing.assert_allclose(layout.read_calib(tmp_path / "calib.txt"), K)
    (tmp_path / "bad.txt").write_text("P2: 1 2 3\n")
    with pytest.raises(InputError, match=r"bad.txt:1: P2 needs 12 numbers"):
        layout.read_calib(tmp_path / "bad.txt")


def test_audio_window_follows_timestamps():
    t = np.array([0.0, 0.1, 0.2])
    assert layout.audio_window(t, 0) == (0, 4410)
    assert layout.audio_window(t, 1) == (4410, 8820)


def test_read_sequence_reports_what_it_holds(tmp_path):
    _make_sequence(tmp_path)
    info = layout.read_sequence(tmp_path, "00", require_poses=True)
    assert info.num_frames == 4 and info.poses.shape == (4, 4, 4)
    assert not (info.has_audio or info.has_mask or info.has_depth or info.has_flow)
    assert layout.list_sequences(tmp_path) == ["00"]
    assert info.frame_path(3).name == "000003.png"


def test_missing_frame_is_named(tmp_path):
    p = _make_sequence(tmp_path)
    (p.image_dir / "000002.png").unlink()
    with pytest.raises(InputError, match="sequence 00: frame 000002.png is missing"):
        layout.read_sequence(tmp_path, "00")


def test_pose_count_mismatch_is_named(tmp_path):
    _make_sequence(tmp_path)
    layout.write_poses(tmp_path, "00", np.tile(np.eye(4), (3, 1, 1)))
    with pytest.raises(InputError, match="3 poses for 4 frames"):
        layout.read_sequence(tmp_path, "00")


def test_times_not_increasing_names_the_line(tmp_path):
    p = _make_sequence(tmp_path)
    p.times.write_text("0.0\n0.1\n0.1\n0.3\n")
    with pytest.raises(InputError, match=r"times.txt:3: times not strictly increasing at frame 2"):
        layout.read_sequence(tmp_path, "00")


def test_missing_poses_when_required(tmp_path):
    _make_sequence(tmp_path, poses=False)
    assert layout.read_sequence(tmp_path, "00").poses is None
    with pytest.raises(InputError, match="no pose file"):
        layout.read_sequence(tmp_path, "00", require_poses=True)


def test_not_a_dataset_root(tmp_path):
    with pytest.raises(MissingFileError, match="not a dataset root"):
        layout.list_sequences(tmp_path)


def test_unreadable_image_is_named(tmp_path):
    (tmp_path / "x.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="unreadable or corrupt image"):
        layout.read_image(tmp_path / "x.png")


def test_label_folder_with_wrong_count(tmp_path):
    p = _make_sequence(tmp_path)
    layout.write_mask(p.mask_dir / "000000.png", np.zeros((12, 16), np.uint8))
    with pytest.raises(InputError, match="1 mask files for 4 frames"):
        layout.read_sequence(tmp_path, "00")


def test_atomic_writes_get_ordinary_permissions(tmp_path):
    """Regression: files written through mkstemp kept mode 0600 (not readable by the group)."""
    import os

    from xvo.fileio import write_text_atomic

    write_text_atomic(tmp_path / "a.txt", "x")
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~umask
