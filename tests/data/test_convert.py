"""Converters: tiny KITTI, nuScenes and Argoverse 2 datasets in their real on-disk formats; the
converted poses are checked against hand-computed values."""

from __future__ import annotations

import json
import random
import re
from pathlib import Path

import numpy as np
import pytest

from xvo import layout
from xvo.cli import main
from xvo.data import SequenceDataset
from xvo.data.convert.argoverse2 import convert_argoverse2, interpolate_poses
from xvo.data.convert.kitti import check_kitti, convert_kitti
from xvo.data.convert.nuscenes import convert_nuscenes
from xvo.errors import InputError, MissingFileError
from xvo.geometry import euler_to_rotation, invert_pose, make_pose

# camera axes in the vehicle frame (x forward, y left, z up): cam x = -y, cam y = -z, cam z = x
R_EGO_CAM = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
Q_EGO_CAM_WXYZ = [0.5, -0.5, 0.5, -0.5]  # the same rotation as a quaternion (w, x, y, z)


def Ry(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _jpeg(path: Path, level: int, size=(48, 32)) -> None:
    img = np.full((size[1], size[0], 3), level, np.uint8)
    layout.write_image(path, img)


# --------------------------------------------------------------------------- KITTI


def write_kitti(root: Path, seq: str = "00", n: int = 4, poses: int | None = None) -> None:
    sp = layout.SequencePaths(root, seq)
    for i in range(n):
        layout.write_image(sp.image_dir / layout.frame_name(i), np.full((20, 30, 3), 10 * i, np.uint8))
    sp.times.write_text("".join(f"{0.1036 * i:.6e}\n" for i in range(n)))
    P = "7.188560e+02 0.000000e+00 6.071928e+02 0.000000e+00 0.000000e+00 7.188560e+02 1.852157e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00"
    sp.calib.write_text("".join(f"P{k}: {P}\n" for k in range(4)) + "Tr: " + " ".join(["0"] * 12) + "\n")
    T = make_pose(np.tile(np.eye(3), (poses or n, 1, 1)), np.stack([np.zeros(poses or n)] * 2 + [np.arange(poses or n) * 0.8], 1))
    layout.write_poses(root, seq, T)


def test_kitti_read_in_place_and_view(tmp_path):
    write_kitti(tmp_path / "kitti")
    (info,) = check_kitti(tmp_path / "kitti")
    assert info.num_frames == 4 and info.poses is not None and info.has_calib
    np.testing.assert_allclose(layout.read_calib(info.paths.calib)[0, 0], 718.856)
    ds = SequenceDataset(tmp_path / "kitti", size=(20, 30), audio_len=0)
    np.testing.assert_allclose(ds[1]["translation"].numpy(), [0, 0, 0.8], atol=1e-6)
    assert main(["convert", "kitti", "--dataroot", str(tmp_path / "kitti"), "--out", str(tmp_path / "view")]) == 0
    view = layout.read_sequence(tmp_path / "view", "00")
    assert view.num_frames == 4 and view.frame_path(0).is_symlink() and view.meta["resolution"] == [30, 20]
    assert view.meta["complete"] and not view.meta["audio"]
    assert convert_kitti(tmp_path / "kitti", tmp_path / "view") == []  # complete: skipped


def test_kitti_library_errors_name_the_parameters(tmp_path, capsys):
    """A Python caller is told about convert_kitti's parameters; the words serve the CLI too."""
    write_kitti(tmp_path / "kitti")
    cases = [(dict(out=tmp_path / "kitti"), "out must differ from dataroot"),
             (dict(seqs=["../x"]), "seqs: sequence name '../x'"),
             (dict(camera="../image_2"), "camera: camera folder '../image_2'")]
    for kw, msg in cases:
        with pytest.raises(InputError, match=re.escape(msg)) as e:
            convert_kitti(**(dict(dataroot=tmp_path / "kitti", out=tmp_path / "view") | kw))
        assert "--" not in str(e.value)
    assert main(["convert", "kitti", "--dataroot", str(tmp_path / "kitti"), "--out", str(tmp_path / "kitti")]) == 2
    assert "out must differ from dataroot" in capsys.readouterr().err


def test_kitti_pose_count_mismatch(tmp_path, capsys):
    write_kitti(tmp_path, n=4, poses=3)
    assert main(["convert", "kitti", "--dataroot", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "poses/00.txt: sequence 00: 3 poses for 4 frames" in err and "Traceback" not in err


def test_kitti_missing_frame(tmp_path):
    write_kitti(tmp_path, n=4)
    (tmp_path / "sequences/00/image_2/000001.png").unlink()
    with pytest.raises(InputError, match=r"sequence 00: frame 000001\.png is missing"):
        check_kitti(tmp_path)


def test_real_kitti06_frames(tmp_path, shared_data):
    """Frames 12-14 of KITTI 06 with their ground truth: the relative pose label of the pair."""
    src = shared_data / "real" / "kitti06"
    gt = shared_data / "trajectories" / "kitti" / "06.txt"
    if not (src / "kitti06-14-color.png").is_file() or not gt.is_file():
        pytest.skip("KITTI 06 frames not in ../shared/data")
    sp = layout.SequencePaths(tmp_path, "06")
    for i, f in enumerate((12, 13, 14)):
        layout.write_image(sp.image_dir / layout.frame_name(i), layout.read_image(src / f"kitti06-{f}-color.png"))
    times = layout.read_times(src / "times.txt")
    layout.write_times(sp.times, times[12:15])
    lines = gt.read_text().splitlines()[12:15]
    T = np.array([[float(v) for v in ln.split()] + [0, 0, 0, 1] for ln in lines]).reshape(3, 4, 4)
    layout.write_poses(tmp_path, "06", T)
    it = SequenceDataset(tmp_path, size=(192, 640), audio_len=0)[0]
    rel = invert_pose(T[0]) @ T[1]
    np.testing.assert_allclose(it["translation"].numpy(), rel[:3, 3], atol=1e-5)
    assert 1.0 < float(it["translation"][2]) < 1.4  # about 1.2 m forward in 0.1 s
    assert it["img1"].shape == (3, 192, 640)


# --------------------------------------------------------------------------- nuScenes


def _tok(prefix: str, i: int) -> str:
    return f"{prefix}{i:030d}"[:32]


def write_nuscenes(root: Path, version: str = "v1.0-mini") -> dict:
    """Two scenes in the devkit's table schema; scene-0001 has CAM_FRONT key frames and sweeps
    (listed out of order), a CAM_BACK and a LIDAR_TOP stream that must be ignored."""
    vdir = root / version
    vdir.mkdir(parents=True)
    sensors = [
        {"token": "s_cf", "channel": "CAM_FRONT", "modality": "camera"},
        {"token": "s_cb", "channel": "CAM_BACK", "modality": "camera"},
        {"token": "s_lt", "channel": "LIDAR_TOP", "modality": "lidar"},
    ]
    calib = [
        {"token": "c_cf", "sensor_token": "s_cf", "translation": [1.7, 0.0, 1.5], "rotation": Q_EGO_CAM_WXYZ,
         "camera_intrinsic": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]]},
        {"token": "c_cb", "sensor_token": "s_cb", "translation": [0.0, 0.0, 1.5], "rotation": [0.5, -0.5, -0.5, 0.5],
         "camera_intrinsic": [[809.2, 0.0, 829.2], [0.0, 809.2, 481.8], [0.0, 0.0, 1.0]]},
        {"token": "c_lt", "sensor_token": "s_lt", "translation": [0.9, 0.0, 1.8], "rotation": [1, 0, 0, 0], "camera_intrinsic": []},
    ]
    logs = [
        {"token": "log1", "logfile": "n015-2018-07-24-11-22-45+0800", "vehicle": "n015", "date_captured": "2018-07-24", "location": "singapore-onenorth"},
        {"token": "log2", "logfile": "n008-2018-08-01-15-16-36-0400", "vehicle": "n008", "date_captured": "2018-08-01", "location": "boston-seaport"},
    ]
    t0 = 1532402927612460
    # scene-0001: ego at x = 0, 2, 2 (+1 left, yawed 90 deg left) and then 3 more metres
    ego_states = [((0, 0, 0), (1, 0, 0, 0)), ((2, 0, 0), (1, 0, 0, 0)),
                  ((2, 1, 0), (np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4))), ((2, 4, 0), (np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)))]
    stamps = [t0, t0 + 83_000, t0 + 166_000, t0 + 250_000]
    key = [True, False, False, True]
    samples = [{"token": "smp1_0", "timestamp": stamps[0], "prev": "", "next": "smp1_1", "scene_token": "scn1", "data": {}, "anns": []},
               {"token": "smp1_1", "timestamp": stamps[3], "prev": "smp1_0", "next": "", "scene_token": "scn1", "data": {}, "anns": []}]
    ego, sd = [], []
    for i, ((t, q), ts) in enumerate(zip(ego_states, stamps, strict=True)):
        ego.append({"token": f"ego1_{i}", "timestamp": ts, "rotation": list(q), "translation": list(t)})
        folder = "samples" if key[i] else "sweeps"
        fn = f"{folder}/CAM_FRONT/n015-2018-07-24-11-22-45+0800__CAM_FRONT__{ts}.jpg"
        _jpeg(root / fn, 20 * i + 10)
        sd.append({"token": f"sd1_{i}", "sample_token": "smp1_0" if i < 3 else "smp1_1", "ego_pose_token": f"ego1_{i}",
                   "calibrated_sensor_token": "c_cf", "timestamp": ts, "fileformat": "jpg", "is_key_frame": key[i],
                   "height": 32, "width": 48, "filename": fn, "prev": "", "next": ""})
        fnb = f"{folder}/CAM_BACK/n015__CAM_BACK__{ts}.jpg"
        _jpeg(root / fnb, 200)
        ego.append({"token": f"egob_{i}", "timestamp": ts + 10, "rotation": [1, 0, 0, 0], "translation": [9, 9, 9]})
        sd.append({"token": f"sdb_{i}", "sample_token": "smp1_0", "ego_pose_token": f"egob_{i}", "calibrated_sensor_token": "c_cb",
                   "timestamp": ts + 10, "fileformat": "jpg", "is_key_frame": key[i], "height": 32, "width": 48,
                   "filename": fnb, "prev": "", "next": ""})
    sd.append({"token": "sdl_0", "sample_token": "smp1_0", "ego_pose_token": "ego1_0", "calibrated_sensor_token": "c_lt",
               "timestamp": t0 + 5, "fileformat": "pcd", "is_key_frame": True, "height": 0, "width": 0,
               "filename": "samples/LIDAR_TOP/x.pcd.bin", "prev": "", "next": ""})
    # scene-0002 (another region): two key frames straight ahead
    for i in range(2):
        ts = t0 + 10_000_000 + 500_000 * i
        samples.append({"token": f"smp2_{i}", "timestamp": ts, "prev": "", "next": "", "scene_token": "scn2", "data": {}, "anns": []})
        ego.append({"token": f"ego2_{i}", "timestamp": ts, "rotation": [1, 0, 0, 0], "translation": [100 + 5 * i, 50, 0]})
        fn = f"samples/CAM_FRONT/n008__CAM_FRONT__{ts}.jpg"
        _jpeg(root / fn, 100)
        sd.append({"token": f"sd2_{i}", "sample_token": f"smp2_{i}", "ego_pose_token": f"ego2_{i}", "calibrated_sensor_token": "c_cf",
                   "timestamp": ts, "fileformat": "jpg", "is_key_frame": True, "height": 32, "width": 48, "filename": fn,
                   "prev": "", "next": ""})
    random.Random(0).shuffle(sd)
    scenes = [
        {"token": "scn1", "log_token": "log1", "nbr_samples": 2, "first_sample_token": "smp1_0", "last_sample_token": "smp1_1",
         "name": "scene-0001", "description": "turn left"},
        {"token": "scn2", "log_token": "log2", "nbr_samples": 2, "first_sample_token": "smp2_0", "last_sample_token": "smp2_1",
         "name": "scene-0002", "description": "straight"},
    ]
    tables = {"scene": scenes, "sample": samples, "sample_data": sd, "ego_pose": ego, "calibrated_sensor": calib,
              "sensor": sensors, "log": logs}
    for name, recs in tables.items():
        (vdir / f"{name}.json").write_text(json.dumps(recs, indent=0))
    return tables


def test_nuscenes_hand_computed_poses(tmp_path):
    write_nuscenes(tmp_path / "nus")
    rc = main(["convert", "nuscenes", "--dataroot", str(tmp_path / "nus"), "--version", "v1.0-mini",
               "--out", str(tmp_path / "out"), "--quiet"])
    assert rc == 0
    info = layout.read_sequence(tmp_path / "out", "scene-0001")
    assert info.num_frames == 4 and info.image_ext == ".jpg"
    np.testing.assert_allclose(info.times, [0, 0.083, 0.166, 0.25], atol=1e-9)
    # frames in timestamp order: grey levels 10, 30, 50, 70 (CAM_BACK's 200 never appears)
    levels = [int(layout.read_image(info.frame_path(i)).mean()) for i in range(4)]
    assert levels == pytest.approx([10, 30, 50, 70], abs=2)
    P = info.poses
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-12)
    # 2 m straight ahead: camera z
    np.testing.assert_allclose(P[1][:3, 3], [0, 0, 2], atol=1e-9)
    np.testing.assert_allclose(P[1][:3, :3], np.eye(3), atol=1e-9)
    # moved 1 m left and yawed 90 deg left about "up" (camera -y): the camera sits at
    # ego (2, 1) + Rz(90) (1.7, 0, 1.5) = (2, 2.7, 1.5) vs (1.7, 0, 1.5): world (0.3, 2.7, 0)
    # -> camera 0 frame (x = -y_w, y = -z_w, z = x_w) = (-2.7, 0, 0.3); rotation Ry(-90)
    np.testing.assert_allclose(P[2][:3, 3], [-2.7, 0, 0.3], atol=1e-9)
    np.testing.assert_allclose(P[2][:3, :3], Ry(-90), atol=1e-9)
    np.testing.assert_allclose(P[3][:3, 3], [-5.7, 0, 0.3], atol=1e-9)
    K = layout.read_calib(info.paths.calib)
    np.testing.assert_allclose(K, [[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    assert info.meta["region"] == "singapore-onenorth" and info.meta["key_frames"] == 2 and info.meta["frames"] == 4
    other = layout.read_sequence(tmp_path / "out", "scene-0002")
    np.testing.assert_allclose(other.poses[1][:3, 3], [0, 0, 5], atol=1e-9)
    assert other.meta["region"] == "boston-seaport"
    # the dataset reads the result: relative pose of pair (1, 2) in camera 1
    it = SequenceDataset(tmp_path / "out", seqs=["scene-0001"], size=(32, 48), audio_len=0)[1]
    np.testing.assert_allclose(it["translation"].numpy(), [-2.7, 0, -1.7], atol=1e-5)
    np.testing.assert_allclose(it["euler"].numpy(), [0, -90, 0], atol=1e-3)


def test_nuscenes_filters_and_resume(tmp_path):
    write_nuscenes(tmp_path / "nus")
    out = tmp_path / "out"
    assert convert_nuscenes(tmp_path / "nus", out, "v1.0-mini", regions=["boston-seaport"]) == ["scene-0002"]
    assert convert_nuscenes(tmp_path / "nus", out, "v1.0-mini", scenes=["scene-0001", "scn2"]) == ["scene-0001"]
    assert convert_nuscenes(tmp_path / "nus", out, "v1.0-mini") == []
    assert convert_nuscenes(tmp_path / "nus", out, "v1.0-mini", mode="copy", overwrite=True) == ["scene-0001", "scene-0002"]
    assert not (out / "sequences/scene-0001/image_2/000000.jpg").is_symlink()
    with pytest.raises(InputError, match=r"no such scene\(s\) \['scene-9999'\]"):
        convert_nuscenes(tmp_path / "nus", out, "v1.0-mini", scenes=["scene-9999"])
    with pytest.raises(InputError, match=r"unknown region\(s\) \['mars'\]"):
        convert_nuscenes(tmp_path / "nus", out, "v1.0-mini", regions=["mars"])


def test_nuscenes_wrong_schema(tmp_path, capsys):
    tables = write_nuscenes(tmp_path / "nus")
    del tables["ego_pose"][3]["rotation"]
    (tmp_path / "nus/v1.0-mini/ego_pose.json").write_text(json.dumps(tables["ego_pose"]))
    rc = main(["convert", "nuscenes", "--dataroot", str(tmp_path / "nus"), "--version", "v1.0-mini", "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "ego_pose.json: record 3: missing field(s) ['rotation']" in err and "Traceback" not in err


def test_nuscenes_missing_table_and_image(tmp_path):
    write_nuscenes(tmp_path / "nus")
    with pytest.raises(MissingFileError, match="no such nuScenes version folder"):
        convert_nuscenes(tmp_path / "nus", tmp_path / "o", "v1.0-trainval")
    (tmp_path / "nus/v1.0-mini/log.json").unlink()
    with pytest.raises(MissingFileError, match=r"log\.json: nuScenes table missing"):
        convert_nuscenes(tmp_path / "nus", tmp_path / "o", "v1.0-mini")
    write_nuscenes(tmp_path / "nus2")
    next((tmp_path / "nus2/sweeps/CAM_FRONT").iterdir()).unlink()
    with pytest.raises(InputError, match="image of sample_data sd1_. is missing"):
        convert_nuscenes(tmp_path / "nus2", tmp_path / "o", "v1.0-mini")
    assert not (tmp_path / "o/sequences/scene-0001/meta.json").exists()


# --------------------------------------------------------------------------- Argoverse 2


def _write_feather(path: Path, columns: dict) -> None:
    pa = pytest.importorskip("pyarrow")
    import pyarrow.feather as feather

    path.parent.mkdir(parents=True, exist_ok=True)
    feather.write_feather(pa.table(columns), str(path))


def write_av2_log(root: Path, log_id: str = "0c6e62d7-bdfa-3061-8d3d-03b13aa21f68", n_images: int = 9,
                  yaw_rate_deg: float = 0.0, drop_column: str | None = None) -> Path:
    """A log in the AV2 sensor layout: ring_front_center at 20 Hz (stamps not on the pose
    clock), ego poses at 10 Hz moving 10 m/s forward (x) with an optional constant yaw rate."""
    log = root / "test" / log_id
    t0 = 315967376899927209
    cam = log / "sensors" / "cameras" / "ring_front_center"
    for i in range(n_images):
        _jpeg(cam / f"{t0 + 50_000_000 * i}.jpg", 10 + 20 * i)
    _jpeg(log / "sensors" / "cameras" / "ring_rear_left" / f"{t0}.jpg", 250)
    pose_t = t0 - 20_000_000 + 100_000_000 * np.arange(-1, n_images // 2 + 3)
    s = (pose_t - t0) / 1e9
    yaw = np.radians(yaw_rate_deg) * s
    x = 10.0 * s
    cols = {"timestamp_ns": pose_t.astype(np.int64), "qw": np.cos(yaw / 2), "qx": np.zeros_like(s), "qy": np.zeros_like(s),
            "qz": np.sin(yaw / 2), "tx_m": x, "ty_m": np.zeros_like(s), "tz_m": np.full_like(s, 0.3)}
    if drop_column:
        cols.pop(drop_column)
    _write_feather(log / "city_SE3_egovehicle.feather", cols)
    _write_feather(log / "calibration" / "egovehicle_SE3_sensor.feather", {
        "sensor_name": ["ring_front_center", "ring_rear_left", "stereo_front_left"],
        "qw": [0.5, 0.5, 0.5], "qx": [-0.5, 0.5, -0.5], "qy": [0.5, 0.5, 0.5], "qz": [-0.5, 0.5, -0.5],
        "tx_m": [1.6, -1.0, 1.6], "ty_m": [0.0, 0.5, 0.2], "tz_m": [1.4, 1.4, 1.5]})
    _write_feather(log / "calibration" / "intrinsics.feather", {
        "sensor_name": ["ring_front_center", "ring_rear_left", "stereo_front_left"],
        "fx_px": [1773.5, 1686.0, 1686.0], "fy_px": [1773.5, 1686.0, 1686.0], "cx_px": [775.0, 1024.0, 1024.0],
        "cy_px": [1020.0, 775.0, 775.0], "k1": [-0.24, -0.24, -0.2], "k2": [-0.04, -0.04, -0.03], "k3": [0.0, 0.0, 0.0],
        "height_px": [2048, 1550, 1550], "width_px": [1550, 2048, 2048]})
    return log


def test_argoverse2_straight_subsampled_to_10hz(tmp_path):
    pytest.importorskip("pyarrow")
    write_av2_log(tmp_path / "av2")
    rc = main(["convert", "argoverse2", "--dataroot", str(tmp_path / "av2"), "--split", "test", "--out", str(tmp_path / "out"), "--quiet"])
    assert rc == 0
    (seq,) = layout.list_sequences(tmp_path / "out")
    info = layout.read_sequence(tmp_path / "out", seq)
    assert info.num_frames == 5  # 9 images at 20 Hz -> 0, 2, 4, 6, 8
    np.testing.assert_allclose(info.times, [0, 0.1, 0.2, 0.3, 0.4], atol=1e-9)
    levels = [int(layout.read_image(info.frame_path(i)).mean()) for i in range(5)]
    assert levels == pytest.approx([10, 50, 90, 130, 170], abs=2)
    # 10 m/s forward = 1 m per frame along the camera's z; nothing else moves
    np.testing.assert_allclose(info.poses[:, :3, 3], np.stack([np.zeros(5), np.zeros(5), np.arange(5.0)], 1), atol=1e-9)
    np.testing.assert_allclose(info.poses[:, :3, :3], np.tile(np.eye(3), (5, 1, 1)), atol=1e-9)
    K = layout.read_calib(info.paths.calib)
    np.testing.assert_allclose(K, [[1773.5, 0, 775.0], [0, 1773.5, 1020.0], [0, 0, 1]])
    assert info.meta["resolution"] == [1550, 2048] and info.meta["source_frames"] == 9 and info.meta["camera"] == "ring_front_center"


def test_argoverse2_turning_interpolated(tmp_path):
    pytest.importorskip("pyarrow")
    write_av2_log(tmp_path / "av2", yaw_rate_deg=30.0)
    convert_argoverse2(tmp_path / "av2", tmp_path / "out", "test")
    (seq,) = layout.list_sequences(tmp_path / "out")
    P = layout.read_sequence(tmp_path / "out", seq).poses
    # image k at s = 0.1 k: yaw 3 k deg (interpolated between 10 Hz poses 20 ms off the image clock)
    for k in range(1, 5):
        s = 0.1 * k
        yaw = np.radians(30 * s)
        Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        cam_w = np.array([10 * s, 0, 0.3]) + Rz @ [1.6, 0, 1.4]
        d = cam_w - np.array([1.6, 0, 1.7])
        np.testing.assert_allclose(P[k][:3, 3], [-d[1], -d[2], d[0]], atol=1e-6)
        np.testing.assert_allclose(P[k][:3, :3], Ry(-30 * s), atol=1e-9)


def test_interpolate_poses_slerp_and_span():
    t = np.array([0, 100, 200], dtype=np.int64)
    R = euler_to_rotation(np.array([[0, 0, 0], [0, 20, 0], [0, 40, 0]], float), degrees=True)
    T = make_pose(R, np.array([[0, 0, 0], [1, 0, 0], [3, 0, 0]], float))
    out, ok = interpolate_poses(t, T, np.array([25, 100, 150, 250, -1], dtype=np.int64))
    assert list(ok) == [True, True, True, False, False]
    np.testing.assert_allclose(out[0][:3, 3], [0.25, 0, 0])
    np.testing.assert_allclose(out[2][:3, 3], [2.0, 0, 0])
    np.testing.assert_allclose(out[0][:3, :3], euler_to_rotation(np.array([0, 5.0, 0]), degrees=True), atol=1e-12)
    np.testing.assert_allclose(out[2][:3, :3], euler_to_rotation(np.array([0, 30.0, 0]), degrees=True), atol=1e-12)
    np.testing.assert_allclose(out[1], T[1], atol=1e-12)


def test_argoverse2_wrong_schema(tmp_path, capsys):
    pytest.importorskip("pyarrow")
    write_av2_log(tmp_path / "av2", drop_column="qw")
    rc = main(["convert", "argoverse2", "--dataroot", str(tmp_path / "av2"), "--out", str(tmp_path / "o"), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "city_SE3_egovehicle.feather: wrong schema: missing column(s) ['qw']" in err and "Traceback" not in err


def test_argoverse2_other_camera_and_errors(tmp_path):
    pytest.importorskip("pyarrow")
    log = write_av2_log(tmp_path / "av2")
    with pytest.raises(InputError, match="no images for camera stereo_front_left"):
        convert_argoverse2(tmp_path / "av2", tmp_path / "o", camera="stereo_front_left")
    with pytest.raises(InputError, match="unknown camera"):
        convert_argoverse2(tmp_path / "av2", tmp_path / "o", camera="fisheye")
    with pytest.raises(MissingFileError, match="no such Argoverse 2 split"):
        convert_argoverse2(tmp_path / "av2", tmp_path / "o", split="val")
    (log / "sensors/cameras/ring_front_center/not-a-time.jpg").write_bytes(b"x")
    with pytest.raises(InputError, match="not a timestamp in nanoseconds"):
        convert_argoverse2(tmp_path / "av2", tmp_path / "o")
    (log / "calibration/intrinsics.feather").write_bytes(b"garbage")
    (log / "sensors/cameras/ring_front_center/not-a-time.jpg").unlink()
    with pytest.raises(InputError, match=r"intrinsics\.feather: unreadable feather table"):
        convert_argoverse2(tmp_path / "av2", tmp_path / "o")


def _spoil_av2(log: Path, table: str, column: str, value: float, row: int = 1) -> None:
    """Set one cell of an AV2 table (``table`` relative to the log) to ``value``."""
    import pyarrow.feather as feather

    path = log / table
    cols = {c: feather.read_table(str(path)).column(c).to_numpy(zero_copy_only=False).copy()
            for c in feather.read_table(str(path)).column_names}
    cols[column] = cols[column].astype(np.float64) if column != "sensor_name" else cols[column]
    cols[column][row] = value
    if column in ("qw", "qx", "qy", "qz") and value == 0.0:
        for q in ("qw", "qx", "qy", "qz"):
            cols[q] = cols[q].astype(np.float64)
            cols[q][row] = 0.0
    _write_feather(path, cols)


# Poses and intrinsics that cannot be right: one line naming the table and the row, exit 2,
# nothing written (they were written as they were, or crashed an SVD).
AV2_IMPOSSIBLE = [
    ("ego quaternion of norm 5", "city_SE3_egovehicle.feather", "qw", 5.0, 1, "row 1: quaternion (qw, qx, qy, qz) of norm 5"),
    ("zero ego quaternion", "city_SE3_egovehicle.feather", "qw", 0.0, 2, "row 2: quaternion (qw, qx, qy, qz) of norm 0"),
    ("zero extrinsic quaternion", "calibration/egovehicle_SE3_sensor.feather", "qw", 0.0, 0, "row 0: quaternion"),
    ("1e300 m translation", "city_SE3_egovehicle.feather", "tx_m", 1e300, 3, "row 3: translation"),
    ("zero focal length", "calibration/intrinsics.feather", "fx_px", 0.0, 0, "row 0: fx 0"),
    ("negative focal length", "calibration/intrinsics.feather", "fy_px", -1773.5, 0, "all must be positive"),
    ("principal point off the image", "calibration/intrinsics.feather", "cx_px", 5000.0, 0, "principal point (5000, 1020)"),
]


@pytest.mark.parametrize("table, column, value, row, fragment", [c[1:] for c in AV2_IMPOSSIBLE],
                         ids=[c[0] for c in AV2_IMPOSSIBLE])
def test_argoverse2_impossible_poses_and_intrinsics_are_refused(tmp_path, capsys, table, column, value, row, fragment):
    pytest.importorskip("pyarrow")
    log = write_av2_log(tmp_path / "av2")
    _spoil_av2(log, table, column, value, row)
    rc = main(["convert", "argoverse2", "--dataroot", str(tmp_path / "av2"), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and fragment in err and table.split("/")[-1] in err and "Traceback" not in err, err
    assert err.count("\n") == 1
    assert not list((tmp_path / "o").glob("sequences/*/image_2/*"))


def _ns_equal_times(vdir: Path, tables: dict) -> None:
    for r in tables["sample_data"]:
        r["timestamp"] = 1532402927612460
    (vdir / "sample_data.json").write_text(json.dumps(tables["sample_data"]))


def _ns_long_integer(vdir: Path, tables: dict) -> None:
    text = (vdir / "ego_pose.json").read_text()
    (vdir / "ego_pose.json").write_text(re.sub(r'"timestamp": \d+', '"timestamp": ' + "9" * 5000, text, count=1))


def _ns_long_float(vdir: Path, tables: dict) -> None:
    text = (vdir / "ego_pose.json").read_text()
    (vdir / "ego_pose.json").write_text(re.sub(r'"translation": \[\s*[-\d.]+', '"translation": [' + "1" * 5000 + ".5",
                                               text, count=1))


# Tables that cannot be right: one line naming the file, exit 2 (they crashed a reduction or the JSON parser).
NUSCENES_IMPOSSIBLE = [
    ("every frame at one timestamp", _ns_equal_times, "sample_data.json: scene scene-0001: its 4 CAM_FRONT frames share 1 timestamp"),
    ("a 5,000-digit integer", _ns_long_integer, "ego_pose.json: a number with too many digits"),
    ("a 5,000-digit decimal", _ns_long_float, "ego_pose.json: record 0: field 'translation' must be a list of 3 finite numbers"),
]


@pytest.mark.parametrize("spoil, fragment", [c[1:] for c in NUSCENES_IMPOSSIBLE], ids=[c[0] for c in NUSCENES_IMPOSSIBLE])
def test_nuscenes_impossible_tables_are_one_line(tmp_path, capsys, spoil, fragment):
    tables = write_nuscenes(tmp_path / "ns")
    spoil(tmp_path / "ns" / "v1.0-mini", tables)
    rc = main(["convert", "nuscenes", "--dataroot", str(tmp_path / "ns"), "--version", "v1.0-mini",
               "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and fragment in err and err.count("\n") == 1 and "Traceback" not in err, err


def test_kitti_without_poses_is_written_with_a_warning(tmp_path, capsys):
    """KITTI's test sequences have no poses: the view is usable (inference, pseudo-labels), and
    the user is told that it carries no ground truth; a --poses folder that is not there is an error."""
    write_kitti(tmp_path / "kitti")
    (tmp_path / "kitti" / "poses" / "00.txt").unlink()
    assert main(["convert", "kitti", "--dataroot", str(tmp_path / "kitti"), "--out", str(tmp_path / "view")]) == 0
    err = capsys.readouterr().err
    assert "warning: no pose file in" in err and "sequence(s) 00: written without ground truth" in err
    assert layout.read_sequence(tmp_path / "view", "00").poses is None
    rc = main(["convert", "kitti", "--dataroot", str(tmp_path / "kitti"), "--out", str(tmp_path / "v2"),
               "--poses", str(tmp_path / "nowhere")])
    err = capsys.readouterr().err
    assert rc == 2 and "nowhere: poses_dir: no such folder" in err and err.count("\n") == 1
