"""Writing sequences: layout, determinism, resume, the CLI and its errors."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from xvo.cli import main
from xvo.errors import InputError
from xvo.layout import read_audio, read_calib, read_meta, read_sequence
from xvo.synth import generate, generate_sequence, is_complete


def _digest(folder) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_sequence_in_the_common_layout(tmp_path):
    generate_sequence("nuscenes", 4, 0.05, 3, tmp_path, "07")
    info = read_sequence(tmp_path, "07", require_poses=True)
    assert info.num_frames == 4 and info.has_mask and info.has_depth and info.has_flow and info.has_audio
    assert len(list(info.paths.flow_dir.glob("*.png"))) == 3
    np.testing.assert_allclose(info.times, np.arange(4) / 12.0, atol=1e-6)
    meta = read_meta(info.paths.meta)
    assert meta["producer"] == "xvo synth" and meta["preset"] == "nuscenes" and meta["seed"] == 3
    assert meta["complete"] is True and meta["version"]
    np.testing.assert_allclose(read_calib(info.paths.calib), np.array(meta["K"]), rtol=1e-10)
    audio, rate = read_audio(info.paths.audio)
    assert rate == 44100 and abs(len(audio) - 4 / 12.0 * 44100) <= 1


def test_deterministic_per_seed(tmp_path):
    for k in ("a", "b"):
        generate_sequence("youtube", 3, 0.05, 11, tmp_path / k, "00")
    generate_sequence("youtube", 3, 0.05, 12, tmp_path / "c", "00")
    a, b, c = (_digest(tmp_path / k) for k in "abc")
    assert a == b
    assert a != c


def test_resume_skips_complete_and_redoes_interrupted(tmp_path):
    names = generate("kitti", 2, 3, 0.05, 0, tmp_path, show_progress=False, audio=False)
    assert names == ["00", "01"]
    seq0 = tmp_path / "sequences" / "00"
    stamp = (seq0 / "meta.json").stat().st_mtime_ns
    before = _digest(tmp_path / "sequences" / "01")
    # Interrupt sequence 01: the meta.json of a started run, a half-written frame.
    meta = tmp_path / "sequences" / "01" / "meta.json"
    meta.write_text(meta.read_text().replace('"complete": true', '"complete": false'))
    (tmp_path / "sequences" / "01" / "image_2" / "000002.png").write_bytes(b"broken")
    assert not is_complete(tmp_path, "01")
    generate("kitti", 2, 3, 0.05, 0, tmp_path, show_progress=False, audio=False)
    assert (seq0 / "meta.json").stat().st_mtime_ns == stamp  # skipped
    assert _digest(tmp_path / "sequences" / "01") == before  # redone identically
    with pytest.raises(InputError, match="other settings"):
        generate("kitti", 2, 4, 0.05, 0, tmp_path, show_progress=False, audio=False)


def test_cli_end_to_end(tmp_path, capsys):
    rc = main(["synth", "--preset", "kitti", "--sequences", "1", "--frames", "3", "--scale", "0.05",
               "--seed", "2", "--out", str(tmp_path), "--quiet", "--no-sensor"])
    assert rc == 0
    assert "00" in capsys.readouterr().out
    assert read_sequence(tmp_path, "00").num_frames == 3


def test_cli_trajectory_folder(tmp_path):
    d = tmp_path / "traj"
    d.mkdir()
    T = np.tile(np.eye(4)[:3].reshape(1, 12), (3, 1))
    T[:, 11] = [0.0, 1.0, 2.0]
    for name in ("a", "b"):
        np.savetxt(d / f"{name}.txt", T)
    rc = main(["synth", "--preset", "argoverse2", "--scale", "0.02", "--out", str(tmp_path / "o"),
               "--trajectory", str(d), "--quiet", "--no-audio"])
    assert rc == 0
    assert sorted(p.name for p in (tmp_path / "o" / "sequences").iterdir()) == ["a", "b"]


@pytest.mark.parametrize("argv,msg", [
    (["--preset", "carla", "--frames", "3"], "unknown preset"),
    (["--preset", "kitti", "--frames", "1"], "--frames must lie in 2-1000000, got 1"),
    (["--preset", "kitti"], "--frames is required"),
    (["--preset", "kitti", "--frames", "3", "--scale", "0"], "--scale must be in [0.01, 4], got 0"),
    (["--preset", "kitti", "--frames", "3", "--sequences", "0"], "--sequences must be at least 1"),
    (["--preset", "kitti", "--trajectory", "/nonexistent/x.txt"], "no such trajectory"),
    (["--preset", "kitti", "--frames", "3", "--crossings-per-km", "-1"], "--crossings-per-km must be in [0, 50], got -1"),
])
def test_cli_bad_arguments_exit_2_with_one_line(tmp_path, capsys, argv, msg):
    rc = main(["synth", *argv, "--out", str(tmp_path), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and "\n" not in err and "Traceback" not in err


@pytest.mark.parametrize("kw, msg", [
    (dict(frames=1), "frames must be at least 2, got 1"),
    (dict(scale=0.0), "scale must be in [0.01, 4], got 0.0"),
    (dict(crossings_per_km=80.0), "crossings_per_km must be in [0, 50], got 80.0"),
])
def test_library_errors_name_the_parameters(tmp_path, kw, msg):
    """A Python caller is told about generate()'s parameters, not about the CLI's flags."""
    args = dict(preset="kitti", sequences=1, frames=3, scale=0.05, seed=0, out=tmp_path / "o") | kw
    with pytest.raises(InputError) as e:
        generate(**args, show_progress=False)
    assert msg in str(e.value) and "--" not in str(e.value)


def test_parallel_workers_write_the_same_dataset(tmp_path):
    generate("kitti", 2, 2, 0.03, 4, tmp_path / "one", show_progress=False, audio=False)
    generate("kitti", 2, 2, 0.03, 4, tmp_path / "two", show_progress=False, audio=False, workers=2)
    assert _digest(tmp_path / "one") == _digest(tmp_path / "two")


def test_never_overwrites_a_sequence_it_did_not_write(tmp_path):
    foreign = tmp_path / "sequences" / "00" / "image_2"
    foreign.mkdir(parents=True)
    (foreign / "000000.png").write_bytes(b"real data")
    with pytest.raises(InputError, match="not written by xvo synth"):
        generate_sequence("kitti", 2, 0.05, 0, tmp_path, "00")
    assert (foreign / "000000.png").read_bytes() == b"real data"


def test_poses_array_changes_are_not_skipped(tmp_path):
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, 2, 3] = [0.0, 1.0, 2.0]
    generate_sequence("kitti", None, 0.03, 0, tmp_path, "00", trajectory=T, audio=False)
    T2 = T.copy()
    T2[:, 2, 3] *= 2
    with pytest.raises(InputError, match="other settings"):
        generate_sequence("kitti", None, 0.03, 0, tmp_path, "00", trajectory=T2, audio=False)


def _moving(traffic_scale: float | None, seed: int) -> tuple[int, int]:
    """(moving vehicles, moving pedestrians) of one small kitti scene."""
    from xvo.synth import build_scene
    from xvo.synth.world import CLASS_PEDESTRIAN, CLASS_VEHICLE

    kw = {} if traffic_scale is None else {"traffic_scale": traffic_scale}
    w = build_scene("kitti", 30, 0.05, seed=seed, sensor=False, **kw).world
    cls = w.group_class[w.group_moving]
    return int(np.sum(cls == CLASS_VEHICLE)), int(np.sum(cls == CLASS_PEDESTRIAN))


def test_traffic_scale_changes_only_the_moving_traffic():
    """1 is the preset's own world (cached renders stay valid); 4 fills the streets; 0 empties
    them but for the car the camera follows (and people on zebra crossings)."""
    seeds = range(4)
    plain = [_moving(None, s) for s in seeds]
    assert [_moving(1.0, s) for s in seeds] == plain
    busy = [_moving(4.0, s) for s in seeds]
    assert sum(v for v, _ in busy) > 2 * sum(v for v, _ in plain) > 0
    assert sum(p for _, p in busy) > sum(p for _, p in plain)
    assert all(v <= 1 for v, _ in (_moving(0.0, s) for s in seeds))


def test_traffic_scale_out_of_range_is_refused(tmp_path, capsys):
    with pytest.raises(InputError, match=r"traffic_scale must be in \[0, 10\], got -1"):
        generate_sequence("kitti", 3, 0.05, 0, tmp_path, "00", traffic_scale=-1.0)
    rc = main(["synth", "--preset", "kitti", "--frames", "3", "--traffic-scale", "12", "--out", str(tmp_path / "o"),
               "--quiet"])
    assert rc == 2 and "--traffic-scale must be in [0, 10], got 12" in capsys.readouterr().err


def _straight(frames: int, step_m: float) -> np.ndarray:
    """(frames, 4, 4) camera poses driving straight ahead, ``step_m`` a frame."""
    T = np.tile(np.eye(4), (frames, 1, 1))
    T[:, 2, 3] = step_m * np.arange(frames)
    return T


def _crossings(poses: np.ndarray, seed: int, rate: float | None) -> np.ndarray:
    """Arclengths of the intersections of the world a kitti sequence along ``poses`` gets."""
    from xvo.synth.generate import get_preset
    from xvo.synth.paths import path_from_poses
    from xvo.synth.presets import draw_settings
    from xvo.synth.world import build_world

    rng = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(6)]
    st = draw_settings(get_preset("kitti"), 0.05, rng[0], crossings_per_km=rate)
    path = path_from_poses(poses, st, "poses")
    return np.asarray(build_world(path, st, rng[2]).crossings) - path.s_cam[0]


def test_slow_training_slice_never_saw_an_intersection():
    """The bug: one intersection per whole 250 m of world gives a 40-frame slice at a creeping
    0.25 m a frame (a 220 m world) none, whatever the seed, so a model trained on such slices
    never sees slow driving at an intersection. A rate gives them the long worlds' density."""
    slow, fast = _straight(40, 0.25), _straight(40, 1.5)
    seeds = range(40)
    assert all(len(_crossings(slow, s, None)) == 0 for s in seeds)
    assert all(len(_crossings(fast, s, None)) >= 1 for s in seeds)  # the rule itself is unchanged
    with_rate = [_crossings(slow, s, 4.0) for s in seeds]
    counts = np.array([len(c) for c in with_rate])
    # Poisson with mean 4 per km over the 170 m where crossings go (the world is 60 m behind the
    # first frame to 150 m ahead of the last): 0.68
    assert 0.35 < counts.mean() < 1.05 and (counts == 0).any() and (counts >= 1).sum() >= 12
    in_view = [((c > -10) & (c < 50)).any() for c in with_rate]
    assert sum(in_view) >= 4  # some slow slices now drive up to or across one
    assert all(len(_crossings(slow, s, 0.0)) == 0 for s in range(5))


def test_sequences_rendered_before_the_crossing_rate_are_complete_for_the_original_rule(tmp_path):
    """Cached renders stay valid: a sequence written before ``crossings_per_km`` existed (no
    such key in its meta.json) is complete for None, and other settings for a rate."""
    import json

    T = _straight(3, 0.5)
    generate_sequence("kitti", None, 0.03, 0, tmp_path, "00", trajectory=T, audio=False)
    meta = tmp_path / "sequences" / "00" / "meta.json"
    m = json.loads(meta.read_text())
    assert m["generation"]["crossings_per_km"] is None
    del m["generation"]["crossings_per_km"]
    meta.write_text(json.dumps(m))
    assert is_complete(tmp_path, "00")
    generate_sequence("kitti", None, 0.03, 0, tmp_path, "00", trajectory=T, audio=False)  # skipped, no error
    with pytest.raises(InputError, match="crossings_per_km=None"):
        generate_sequence("kitti", None, 0.03, 0, tmp_path, "00", trajectory=T, audio=False, crossings_per_km=4.0)


def _ground_frames(texture: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame 0 (linear radiance, grey), its depth and its flow of one straight kitti drive at ``texture``."""
    from xvo.synth import build_scene

    scene = build_scene("kitti", None, 0.26, seed=3, trajectory=_straight(3, 1.0), sensor=False,
                        time_of_day="day", weather="clear", texture=texture)
    fr = scene.renderer.render(0)
    return fr.linear.mean(-1).numpy(), fr.depth.numpy(), fr.flow.numpy()


def test_texture_adds_fine_detail_and_changes_no_geometry():
    """Surface detail is albedo only: depth and flow stay bit for bit; 0 is the original world; the
    road ahead (lower half) gains fine local contrast (the median of a 1-px high-pass over the
    mean level), more at a higher setting."""
    import cv2

    def fine_contrast(img: np.ndarray) -> float:
        lower = img[img.shape[0] // 2 :]
        return float(np.median(np.abs(lower - cv2.GaussianBlur(lower, (0, 0), 1.0))) / np.median(lower))

    plain, depth0, flow0 = _ground_frames(0.0)
    again, _, _ = _ground_frames(0.0)
    assert np.array_equal(plain, again)
    contrast = []
    for tex in (1.0, 3.0):
        img, depth, flow = _ground_frames(tex)
        assert np.array_equal(depth, depth0) and np.array_equal(flow, flow0)
        contrast.append(fine_contrast(img))
    assert fine_contrast(plain) * 1.1 < contrast[0] < contrast[1] / 1.2, (fine_contrast(plain), contrast)


@pytest.mark.parametrize("texture", [-0.5, 5.0, float("nan")])
def test_texture_out_of_range_is_refused(tmp_path, capsys, texture):
    with pytest.raises(InputError, match=r"texture must be in \[0, 4\]"):
        generate_sequence("kitti", 3, 0.05, 0, tmp_path, "00", texture=texture)
    rc = main(["synth", "--preset", "kitti", "--frames", "3", "--texture", str(texture), "--out",
               str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "--texture must be in [0, 4]" in err and "Traceback" not in err


def test_sequence_rendered_without_texture_is_not_reused_for_another(tmp_path):
    """meta.json records the texture; a cached plain render is complete for 0 only (renders from
    before the setting existed count as 0)."""
    import json

    T = _straight(3, 0.5)
    generate_sequence("kitti", None, 0.03, 0, tmp_path, "00", trajectory=T, audio=False)
    meta = tmp_path / "sequences" / "00" / "meta.json"
    m = json.loads(meta.read_text())
    assert m["generation"]["texture"] == 0.0
    del m["generation"]["texture"]
    meta.write_text(json.dumps(m))
    generate_sequence("kitti", None, 0.03, 0, tmp_path, "00", trajectory=T, audio=False)  # skipped, no error
    with pytest.raises(InputError, match="texture=0.0"):
        generate_sequence("kitti", None, 0.03, 0, tmp_path, "00", trajectory=T, audio=False, texture=2.0)


@pytest.mark.parametrize("seed", [3, 11])
def test_a_residential_street_brings_the_far_side_closer(seed):
    """On a street (one lane each way) the camera drives 1.6 m right of the centreline instead of
    5.25 m: what it sees above the horizon on its left (the far side's trees and houses) is about
    12 m to the side instead of about 20 m; on its right (its own kerb) about as near."""
    from xvo.synth import build_scene
    from xvo.synth.presets import AVENUE, STREET

    side, lat = {}, {}
    for street in ("avenue", "street"):
        scene = build_scene("kitti", None, 0.26, seed=seed, trajectory=_straight(3, 1.0), sensor=False,
                            time_of_day="day", weather="clear", street=street)
        d = scene.renderer.render(0).depth.numpy()
        K = scene.settings.K
        h, w = d.shape
        u = np.arange(w)[None, :] - K[0, 2]
        x = u * d / K[0, 0]  # metres to the right of the camera
        above = d[: int(K[1, 2])]  # above the horizon: no ground, sky is far
        xs = x[: int(K[1, 2])]
        seen = np.isfinite(above) & (above < 80.0)
        side[street] = {"left": float(np.median(-xs[seen & (xs < -1.0)])), "right": float(np.median(xs[seen & (xs > 1.0)]))}
        lat[street] = float(np.median(scene.path.lat_cam))
    assert lat["avenue"] == pytest.approx(AVENUE.lanes[-1], abs=0.05)
    assert lat["street"] == pytest.approx(STREET.lanes[-1], abs=0.05)
    assert 8.0 < side["street"]["left"] < 15.0 and side["avenue"]["left"] > 1.4 * side["street"]["left"], side
    assert abs(side["street"]["right"] - side["avenue"]["right"]) < 3.5, side


def test_an_unknown_street_is_refused(tmp_path, capsys):
    with pytest.raises(InputError, match="street must be one of avenue, street"):
        generate_sequence("kitti", 3, 0.05, 0, tmp_path, "00", street="boulevard")
    with pytest.raises(SystemExit) as e:
        main(["synth", "--preset", "kitti", "--frames", "3", "--street", "boulevard", "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and "invalid choice: 'boulevard'" in capsys.readouterr().err
