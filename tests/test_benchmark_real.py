"""benchmarks/real.py: the crop's intrinsics, the classical reference and the speed panel, on the real frames."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from realdata import shared_file

ROOT = Path(__file__).resolve().parents[1]


def _real():
    spec = importlib.util.spec_from_file_location("bench_real", ROOT / "benchmarks" / "real.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("fraction", [0.6, 1.0])
def test_a_centre_crop_keeps_the_focal_length_and_moves_the_principal_point(fraction):
    from xvo.model.frames import centre_crop

    frames = [np.zeros((370, 1226, 3), np.uint8)]
    K = np.array([[707.0, 0, 601.9], [0, 707.0, 183.1], [0, 0, 1]])
    crop, Kc = centre_crop(frames, fraction, K)
    h, w = crop[0].shape[:2]
    assert (h, w) == (round(370 * fraction), round(1226 * fraction))
    assert Kc[0, 0] == K[0, 0] and Kc[0, 2] == pytest.approx(K[0, 2] - (1226 - w) // 2)
    assert Kc[1, 2] == pytest.approx(K[1, 2] - (370 - h) // 2)


def test_the_classical_reference_reads_real_kitti_rotation_with_the_true_intrinsics():
    shared_file("real/kitti07/image_0")
    real = _real()
    frames, gt, K = real.kitti07()
    c = real.classical(frames[60:72], K, gt[60:72])  # a stretch with the car moving
    assert c["pairs"] == 11 and c["rot_err_median"] < 0.3 and c["direction_err_median"] < 5.0, c
    wrong = K.copy()
    wrong[0, 0] = wrong[1, 1] = 0.5 * K[0, 0]  # half the focal length: the geometry no longer fits
    assert real.classical(frames[60:72], wrong, gt[60:72])["rot_err_median"] > c["rot_err_median"]


def test_the_speed_panel_draws_every_video(tmp_path):
    real = _real()
    results = {"models": {"m": {"dashcam": {v: {"times": [0.1, 0.2, 0.3], "speeds": [5.0, 6.0, 5.5]}
                                            for v in ("a", "b", "c")}}}}
    real.plot_speeds(results, tmp_path / "speeds.png")
    assert (tmp_path / "speeds.png").stat().st_size > 10_000


def test_the_scale_probe_reads_the_shipped_model_as_the_real_benchmark_does_and_follows_the_road():
    """benchmarks/flow_sensitivity.py on 17 real KITTI 07 frames: unchanged flow gives the scale of
    predict_frames without the test-time mirror (the probe reads each pair once); the road's flow 1.5x as large (a drive past a road nearer the camera) reads
    farther, half as large shorter."""
    shared_file("real/kitti07/image_0")
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import flow_sensitivity

    from xvo.geometry import relative_poses
    from xvo.infer import predict_frames
    from xvo.model import load_model

    real = _real()
    frames, gt, K = real.kitti07()
    frames, gt = frames[60:77], gt[60:77]
    model = load_model(None).eval()
    s = flow_sensitivity.scales(model, frames, gt, K)
    pred = predict_frames(model, frames, batch_size=16, precision="float32", mirror=False).relative
    expect = np.linalg.norm(pred[:, :3, 3], axis=1).sum() / np.linalg.norm(relative_poses(gt)[:, :3, 3], axis=1).sum()
    assert s["as is"] == pytest.approx(expect, rel=1e-4)
    assert s["road x0.5"] < s["as is"] - 0.03 < s["road x1.5"] - 0.06, s


def test_an_ensemble_averages_its_members_pairs_and_one_member_is_the_model_itself():
    import torch

    from xvo.geometry import orthonormality_error
    from xvo.infer import predict_frames
    from xvo.model import build_model, model_config

    real = _real()
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (40, 64, 3), dtype=np.uint8) for _ in range(4)]
    members = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        members.append(build_model(model_config("plain-cnn", overrides=["input_size=[32,64]", "cnn.channels=[4,8]"])).eval())
    one, _ = real.predict_relative(members[:1], lambda: frames)
    np.testing.assert_allclose(one, predict_frames(members[0], frames).relative)
    both, entropy = real.predict_relative(members, lambda: frames)
    each = [predict_frames(m, frames) for m in members]
    np.testing.assert_allclose(both[:, :3, 3], (each[0].relative[:, :3, 3] + each[1].relative[:, :3, 3]) / 2)
    np.testing.assert_allclose(entropy, (each[0].entropy + each[1].entropy) / 2)
    assert orthonormality_error(both[:, :3, :3]).max() < 1e-6 and both.shape == (3, 4, 4)


def test_the_constant_baseline_of_a_frame_gap_is_that_many_constant_steps():
    """The faster-driving sets (KITTI 07 every 2nd / 4th frame) compare a model with the constant
    step taken ``gap`` times: twice the length of travel, twice the turn."""
    shared_file("trajectories/kitti")
    from xvo.geometry import rotation_to_euler

    real = _real()
    one, two = real.baseline_rel(3), real.baseline_rel(3, 2)
    np.testing.assert_allclose(two, one @ one, atol=1e-12)
    assert np.linalg.norm(two[0, :3, 3]) == pytest.approx(2 * np.linalg.norm(one[0, :3, 3]), rel=1e-3)
    np.testing.assert_allclose(rotation_to_euler(two[:1, :3, :3], degrees=True),
                               2 * rotation_to_euler(one[:1, :3, :3], degrees=True), atol=1e-3)
