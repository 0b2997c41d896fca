"""Camera paths: procedural drives and real trajectories written back exactly."""

from __future__ import annotations

import numpy as np
import pytest

from realdata import shared_file
from xvo.errors import InputError
from xvo.geometry import orthonormality_error
from xvo.synth.paths import path_from_poses, procedural_path
from xvo.synth.presets import AVENUE, PRESETS, draw_settings, get_preset


def _settings(name="kitti", seed=0, scale=0.1):
    return draw_settings(get_preset(name), scale, np.random.default_rng(seed))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_procedural_path_is_a_plausible_drive(seed):
    st = _settings("nuscenes", seed)
    p = procedural_path(300, st, np.random.default_rng(seed))
    T = p.poses
    assert T.shape == (300, 4, 4)
    assert orthonormality_error(T[:, :3, :3]).max() < 1e-9
    np.testing.assert_allclose(T[0, :3, 3], 0.0, atol=1e-12)
    # Camera at its mounting height above the flat road (gravity is +y).
    ground = p.road.points[:, 1].mean()
    np.testing.assert_allclose(ground - T[:, 1, 3], st.camera_height, atol=1e-6)
    assert p.speed.max() <= st.speed_range[1] * 1.05
    acc = np.diff(p.speed) * st.fps
    assert np.abs(acc).max() < 6.0  # no jumps in speed
    assert np.all((p.lat_cam > AVENUE.lanes[0] - 0.3) & (p.lat_cam < AVENUE.lanes[1] + 0.3))  # in its lanes
    np.testing.assert_allclose(p.times, np.arange(300) / st.fps)


def test_procedural_path_deterministic_per_seed():
    a = procedural_path(50, _settings(), np.random.default_rng(7)).poses
    b = procedural_path(50, _settings(), np.random.default_rng(7)).poses
    c = procedural_path(50, _settings(), np.random.default_rng(8)).poses
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_procedural_paths_stop_and_turn_sometimes():
    stops = turns = 0
    for seed in range(12):
        st = _settings("kitti", seed)
        p = procedural_path(600, st, np.random.default_rng(seed))
        stops += int((p.speed < 0.05).any())
        yaw = np.arctan2(p.poses[:, 0, 2], p.poses[:, 2, 2])
        turns += int(np.ptp(np.unwrap(yaw)) > np.radians(60))
    assert stops >= 2 and turns >= 2


def test_presets_match_the_issue():
    assert (PRESETS["kitti"].width, PRESETS["kitti"].height, PRESETS["kitti"].fps) == (1241, 376, 10.0)
    assert (PRESETS["nuscenes"].width, PRESETS["nuscenes"].height, PRESETS["nuscenes"].fps) == (1600, 900, 12.0)
    assert (PRESETS["argoverse2"].width, PRESETS["argoverse2"].height) == (2048, 1550)
    st = _settings("kitti", 0, 0.25)
    assert (st.width, st.height) == (310, 94)
    assert st.K[0, 0] == pytest.approx(718.856 * 310 / 1241)
    for seed in range(20):
        y = _settings("youtube", seed, 0.25)
        hfov = np.degrees(2 * np.arctan(0.5 * y.width / y.K[0, 0]))
        assert 50 - 1e-6 <= hfov <= 110 + 1e-6
    with pytest.raises(InputError, match="unknown preset"):
        get_preset("carla")


@pytest.mark.parametrize("rel", ["trajectories/kitti/00.txt", "trajectories/nuscenes/003.txt",
                                 "trajectories/argoverse2/010.txt"])
def test_road_follows_a_real_trajectory(rel):
    from xvo.synth.world import build_world
    from xvo.trajectory import read_kitti

    poses = read_kitti(shared_file(rel))[:150]
    st = _settings(rel.split("/")[1].replace("argoverse2", "argoverse2"), 0)
    p = path_from_poses(poses, st)
    np.testing.assert_array_equal(p.poses, poses)
    moving = p.speed > 0.5
    if moving.any():
        assert np.median(np.abs(p.lat_cam[moving] - AVENUE.lanes[1])) < 0.5  # driving in the right lane
    # No building stands where the camera drives.
    w = build_world(p, st, np.random.default_rng(0))
    from xvo.synth.world import BOX, M_FACADE

    b = (w.prim_mat == M_FACADE) & (w.prim_type == BOX)
    cams = p.poses_g[:, :3, 3]
    for T, h in zip(w.prim_T[b], w.prim_half[b], strict=True):
        local = (cams - T[:3, 3]) @ T[:3, :3]
        assert not (np.abs(local) < h).all(1).any()


def test_trajectory_comes_back_exactly(tmp_path):
    from xvo.synth import generate_sequence
    from xvo.trajectory import read_kitti

    src = shared_file("trajectories/nuscenes/000.txt")  # 17 significant digits
    generate_sequence("nuscenes", 4, 0.05, 0, tmp_path, "00", trajectory=src, audio=False)
    np.testing.assert_array_equal(read_kitti(tmp_path / "poses" / "00.txt"), read_kitti(src)[:4])


def test_tum_and_synthetic_trajectory_files(tmp_path):
    from xvo.synth import generate_sequence
    from xvo.trajectory import read_kitti, write_tum

    st = _settings()
    poses = procedural_path(5, st, np.random.default_rng(0)).poses
    write_tum(tmp_path / "t.tum", np.arange(5) * 0.1, poses)
    generate_sequence("kitti", None, 0.05, 0, tmp_path / "out", "00", trajectory=tmp_path / "t.tum", audio=False)
    back = read_kitti(tmp_path / "out" / "poses" / "00.txt")
    np.testing.assert_allclose(back, poses, atol=1e-8)


def test_bad_trajectory_names_file_and_line(tmp_path):
    from xvo.synth import generate_sequence

    bad = tmp_path / "bad.txt"
    bad.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(InputError, match=r"bad.txt:2"):
        generate_sequence("kitti", None, 0.05, 0, tmp_path / "o", "00", trajectory=bad)
    with pytest.raises(InputError, match="only 2 poses"):
        good = tmp_path / "good.txt"
        good.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 1\n")
        generate_sequence("kitti", 5, 0.05, 0, tmp_path / "o", "00", trajectory=good)


def test_lane_changes_go_both_ways_and_stay_in_lanes():
    seen_inner = seen_back = 0
    for seed in range(30):
        st = _settings("kitti", seed)
        p = procedural_path(400, st, np.random.default_rng(seed))
        inner = p.lat_cam < AVENUE.lanes[0] + 0.05
        if inner.any():
            seen_inner += 1
            seen_back += int((p.lat_cam[np.argmax(inner):] > AVENUE.lanes[1] - 0.05).any())
        assert np.all(np.abs(np.diff(p.lat_cam)) < 0.6)  # smooth
    assert seen_inner >= 3 and seen_back >= 1
