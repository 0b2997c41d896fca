"""Inference over frame streams (`xvo run`) and the demo pipeline (`xvo demo`)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from xvo.cli import main
from xvo.errors import InputError
from xvo.geometry import relative_poses
from xvo.infer import image_folder_frames, predict_frames, read_frames, write_prediction
from xvo.layout import write_image
from xvo.model import XVO, model_config
from xvo.trajectory import read_kitti, read_tum

TINY = ["input_size=[48,80]"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"
    XVO(model_config("small", overrides=TINY)).save(path)
    return path


def _frames(n=6, h=30, w=50, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (h, w + 2 * n, 3), dtype=np.uint8)
    return [np.ascontiguousarray(base[:, k : k + w]) for k in range(n)]  # a camera panning right


def test_predict_frames_integrates_the_pair_predictions(checkpoint):
    model = XVO.from_pretrained(checkpoint)
    frames = _frames()
    pred = predict_frames(model, iter(frames), batch_size=4)
    assert pred.poses.shape == (6, 4, 4) and pred.relative.shape == (5, 4, 4)
    np.testing.assert_allclose(pred.poses[0], np.eye(4))
    np.testing.assert_allclose(relative_poses(pred.poses), pred.relative, atol=1e-9)
    # batching does not change the result
    one = predict_frames(model, frames, batch_size=1)
    np.testing.assert_allclose(one.relative, pred.relative, atol=1e-5)
    assert np.all(pred.entropy <= 0) and pred.spread.shape == (5, 3)


def test_write_prediction_files_read_back(checkpoint, tmp_path):
    pred = predict_frames(XVO.from_pretrained(checkpoint), _frames())
    paths = write_prediction(pred, tmp_path, name="seq")
    np.testing.assert_allclose(read_kitti(paths["kitti"]), pred.poses, atol=1e-8)
    t, T = read_tum(paths["tum"])
    np.testing.assert_allclose(T, pred.poses, atol=1e-8)
    rows = paths["uncertainty"].read_text().splitlines()
    assert rows[0].startswith("pair,frame_from,frame_to") and len(rows) == 6
    assert paths["plot"].stat().st_size > 10_000


def test_predict_needs_two_frames(checkpoint):
    with pytest.raises(InputError, match="at least two frames"):
        predict_frames(XVO.from_pretrained(checkpoint), _frames(1))


def test_image_folder_checks(tmp_path):
    write_image(tmp_path / "a.png", np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InputError, match="need at least two"):
        image_folder_frames(tmp_path)
    write_image(tmp_path / "b.png", np.zeros((12, 10, 3), np.uint8))
    with pytest.raises(InputError, match="differs from the first frame"):
        list(read_frames(image_folder_frames(tmp_path)))


def test_run_cli_on_an_image_folder_and_a_video(checkpoint, tmp_path, capsys):
    import av

    frames = _frames(8, 48, 64)
    folder = tmp_path / "frames"
    for k, f in enumerate(frames):
        write_image(folder / f"{k:04d}.png", f)
    assert main(["run", str(folder), "--model", str(checkpoint), "--out", str(tmp_path / "o1"), "--no-plot"]) == 0
    assert read_kitti(tmp_path / "o1" / "trajectory.txt").shape == (8, 4, 4)
    assert "path length" in capsys.readouterr().out

    video = tmp_path / "clip.mp4"
    with av.open(str(video), "w") as c:
        s = c.add_stream("mpeg4", rate=20)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        for f in frames * 2:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    out = tmp_path / "o2"
    assert main(["run", str(video), "--model", str(checkpoint), "--out", str(out), "--fps", "10", "--no-plot"]) == 0
    T = read_kitti(out / "trajectory.txt")
    assert len(T) == 8  # 16 frames at 20 fps -> 0.8 s -> 8 frames at 10 fps
    t, _ = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-6)


@pytest.mark.parametrize("args, message", [
    (["run", "nowhere.mp4", "--model", "m.safetensors", "--out", "o"], "no such file or folder"),
    (["run", ".", "--model", "missing.safetensors", "--out", "o"], "checkpoint file not found"),
])
def test_run_cli_errors_are_one_line(tmp_path, args, message):
    out = subprocess.run([sys.executable, "-m", "xvo", *args], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert out.returncode == 2
    assert message in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_demo_runs_the_whole_pipeline(tmp_path):
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--train-sequences", "1", "--frames", "10", "--scale", "0.1",
            "--steps", "2", "--batch", "2", "--device", "cpu"]
    assert main(args) == 0
    metrics = json.loads((out / "eval" / "metrics.json").read_text())
    assert metrics["sequences"]["01"]["frames"] == 10 and metrics["sequences"]["01"]["ate"] > 0
    assert read_kitti(out / "prediction" / "01.txt").shape == (10, 4, 4)
    assert (out / "eval" / "01.png").is_file() and (out / "prediction" / "01.png").is_file()
    # a rerun reuses the data and resumes the finished training: no step is trained again
    log = out / "teacher" / "log.jsonl"
    steps_before = [json.loads(r)["step"] for r in log.read_text().splitlines() if "loss/total" in r]
    assert main(args) == 0
    steps_after = [json.loads(r)["step"] for r in log.read_text().splitlines() if "loss/total" in r]
    assert steps_before == steps_after == [2]  # logged every 20 steps and at the last
