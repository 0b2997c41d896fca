"""The model the package ships: what `xvo run`, `xvo label`, `Odometry` and `load_model()`
use when no model is named, and the one clear error when its file is missing."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from xvo.cli import main
from xvo.errors import MissingFileError
from xvo.model import load_model
from xvo.model.default import default_model_path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from realdata import shared_file  # noqa: E402


@pytest.fixture(scope="module")
def default_model():
    return load_model()


def _video(path: Path, frames: int = 24, size=(96, 160)) -> Path:
    """A clip of a textured wall the camera pans across, 20 fps."""
    import av
    import cv2

    rng = np.random.default_rng(0)
    wall = cv2.GaussianBlur(rng.integers(0, 255, (size[0], size[1] + 3 * frames, 3)).astype(np.uint8), (5, 5), 1.5)
    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=20)
        s.width, s.height, s.pix_fmt = size[1], size[0], "yuv420p"
        for k in range(frames):
            frame = np.ascontiguousarray(wall[:, 3 * k : 3 * k + size[1]])
            for p in s.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


def test_the_shipped_model_is_the_flow_cnn_with_its_training_record(default_model):
    meta = json.loads(default_model_path(check=True).with_suffix(".json").read_text())
    assert default_model.config.name == "flow-cnn" and default_model.config.cnn.input == "flow"
    assert meta["training"]["global_step"] > 0
    pred = default_model.predict_pair(*[np.full((40, 120, 3), v, np.uint8) for v in (90, 90)])
    assert np.isfinite(pred.translation).all() and np.isfinite(pred.entropy).all()


def test_a_missing_default_model_names_the_file_and_how_to_rebuild_it(monkeypatch, tmp_path, capsys):
    import xvo.model.default as default

    monkeypatch.setattr(default, "WEIGHTS_DIR", tmp_path / "weights")
    with pytest.raises(MissingFileError, match=r"default-vo\.safetensors: .*benchmarks/default_model\.py --install"):
        load_model()
    video = _video(tmp_path / "clip.mp4", frames=4)
    assert main(["run", str(video), "--out", str(tmp_path / "o"), "--no-plot"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "default-vo.safetensors" in err and "--model" in err


def test_xvo_run_on_a_video_needs_no_model_and_prints_distance_and_speed(tmp_path, capsys):
    from xvo.trajectory import read_tum

    video = _video(tmp_path / "pan.mp4")
    out = tmp_path / "out"
    assert main(["run", str(video), "--out", str(out), "--no-plot", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "shipped default" in text and "distance" in text and "m/s" in text and "mean rotation entropy" in text
    t, poses = read_tum(out / "pan.tum")
    assert len(t) == 12 and np.isfinite(poses).all()


def test_odometry_without_a_model_runs_the_shipped_one_through_its_test_time_mirror(default_model):
    """No model named: the shipped one, each pair averaged with its mirror (its test_time_mirror)
    unless the caller says otherwise."""
    from xvo.infer import predict_frames
    from xvo.stream import Odometry

    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 255, (60, 180, 3), dtype=np.uint8) for _ in range(3)]
    assert default_model.config.test_time_mirror
    ref = {m: predict_frames(default_model, frames, precision="float32", mirror=m).relative[-1] for m in (True, False)}
    assert not np.allclose(ref[True][:3, 3], ref[False][:3, 3], atol=1e-4)
    np.testing.assert_allclose(ref[False][:3, 3], default_model.predict_pairs(frames[1], frames[2]).translation[0],
                               atol=1e-4)
    for mirror in (None, False):
        live = Odometry(precision="float32", mirror=mirror)  # which model, not which precision (test_runtime.py)
        first = live.push(frames[0])
        assert first.relative is None  # the first frame has no pair
        for f in frames[1:]:
            last = live.push(f)
        np.testing.assert_allclose(last.relative[:3, 3], ref[mirror is None][:3, 3], atol=1e-4)


def test_the_shipped_model_reads_real_kitti_frames_better_than_constant_motion(default_model):
    """Real behaviour on real frames: KITTI 07 (validation only, never trained on), metric, no alignment."""
    from xvo.eval.pairs import real_clip_figures
    from xvo.geometry import relative_poses
    from xvo.infer import predict_frames, read_frames
    from xvo.trajectory import read_trajectory

    folder = shared_file("real/kitti07/image_0")
    files = sorted(folder.glob("*.png"))[:100]
    gt = read_trajectory(shared_file("trajectories/kitti/07.txt")).poses[: len(files)]
    gt_rel = relative_poses(gt)
    pred = predict_frames(default_model, read_frames(files), batch_size=16)
    base = np.tile(np.eye(4), (len(gt_rel), 1, 1))
    base[:, 2, 3] = np.linalg.norm(gt_rel[:, :3, 3], axis=1).mean()  # the clip's own mean step: a hard baseline
    f = real_clip_figures(pred.relative, gt_rel, base)
    assert f["yaw_ratio"] < 0.3, f  # reads the turns (predicting no rotation is 1.0)
    assert f["step_corr"] > 0.5, f  # reads the speed changing (a constant step has none)


def test_the_shipped_model_reads_a_16_9_frame_through_its_centred_band_with_square_pixels(default_model):
    """input_fit: crop. A KITTI-shaped training frame is 3.3:1; a 640 x 360 dashcam frame squashed
    whole to 96 x 320 would have half the vertical focal length of the frames it learned from."""
    import cv2

    assert default_model.config.input_fit == "crop"
    frame = np.random.default_rng(2).integers(0, 255, (360, 640, 3), dtype=np.uint8)
    band = frame[84:276]  # the centred 640 x 192 band: 320 / 96 = 640 / 192
    expect = cv2.resize(band, (320, 96), interpolation=cv2.INTER_AREA)
    got = default_model.prepare_frames(frame)[0].permute(1, 2, 0).mul(255).round().byte().numpy()
    np.testing.assert_array_equal(got, expect)


def test_the_shipped_model_reads_a_real_dashcam_drive_faster_through_its_band_than_squashed(default_model, tmp_path):
    """Real behaviour on a real video (erinflee__road: a rural road, the car moving throughout, no
    ground truth): through the band the speed is plausible for a moving car (median over 2 m/s)
    and faster than with the frame squashed, which shrinks the vertical flow the road makes."""
    import dataclasses

    from xvo.data.ingest import IngestOptions, ingest_video
    from xvo.eval.pairs import speed_figures
    from xvo.infer import predict_frames, read_frames, sequence_frames

    video = shared_file("real/dashcam/erinflee__road.mp4")
    res = ingest_video(video, tmp_path, options=IngestOptions(fps=10.0, max_side=640, audio=False))
    files, times = sequence_frames(tmp_path, res.seq)
    band = speed_figures(predict_frames(default_model, read_frames(files), batch_size=16).relative, times)
    squashed_model = load_model()
    squashed_model.config = dataclasses.replace(squashed_model.config, input_fit="stretch")
    squashed = speed_figures(predict_frames(squashed_model, read_frames(files), batch_size=16).relative, times)
    assert band["median"] > 2.0 and band["backwards"] == 0.0, band
    assert band["median"] > 1.1 * squashed["median"], (band, squashed)
