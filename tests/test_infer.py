"""Inference over frame streams and `xvo run` (the demo pipeline is tested in tests/train/test_learning.py)."""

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
from xvo.infer import (
    folder_times,
    image_folder_frames,
    plot_prediction,
    predict_frames,
    read_frames,
    write_prediction,
)
from xvo.layout import write_image, write_poses, write_times
from xvo.model import build_model, load_model, model_config
from xvo.trajectory import read_kitti, read_tum

TINY = ["input_size=[48,80]"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"
    build_model(model_config("small", overrides=TINY)).save(path)
    return path


def _frames(n=6, h=30, w=50, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (h, w + 2 * n, 3), dtype=np.uint8)
    return [np.ascontiguousarray(base[:, k : k + w]) for k in range(n)]  # a camera panning right


def test_predict_frames_integrates_the_pair_predictions(checkpoint):
    model = load_model(checkpoint)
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
    pred = predict_frames(load_model(checkpoint), _frames())
    paths = write_prediction(pred, tmp_path, name="seq")
    np.testing.assert_allclose(read_kitti(paths["kitti"]), pred.poses, atol=1e-8)
    t, T = read_tum(paths["tum"])
    np.testing.assert_allclose(T, pred.poses, atol=1e-8)
    rows = paths["uncertainty"].read_text().splitlines()
    assert rows[0].startswith("pair,frame_from,frame_to") and len(rows) == 6
    assert paths["plot"].stat().st_size > 10_000


def test_predict_needs_two_frames(checkpoint):
    with pytest.raises(InputError, match="at least two frames"):
        predict_frames(load_model(checkpoint), _frames(1))


def test_image_folder_checks(tmp_path):
    write_image(tmp_path / "a.png", np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InputError, match="need at least two"):
        image_folder_frames(tmp_path)
    write_image(tmp_path / "b.png", np.zeros((12, 10, 3), np.uint8))
    with pytest.raises(InputError, match="mixes 2 kinds of images"):
        image_folder_frames(tmp_path)
    with pytest.raises(InputError, match="differs from the first frame"):
        list(read_frames([tmp_path / "a.png", tmp_path / "b.png"]))


def test_run_cli_on_an_image_folder_and_a_video(checkpoint, tmp_path, capsys):
    import av

    frames = _frames(8, 48, 64)
    folder = tmp_path / "frames"
    for k, f in enumerate(frames):
        write_image(folder / f"{k:04d}.png", f)
    assert main(["run", str(folder), "--model", str(checkpoint), "--out", str(tmp_path / "o1"), "--no-plot"]) == 0
    assert read_kitti(tmp_path / "o1" / "frames.txt").shape == (8, 4, 4)  # named after the folder
    out = capsys.readouterr().out
    assert "distance" in out and "m/s" in out and "times from 10 fps (no times.txt)" in out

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
    T = read_kitti(out / "clip.txt")  # named after the video
    assert len(T) == 8  # 16 frames at 20 fps -> 0.8 s -> 8 frames at 10 fps
    t, _ = read_tum(out / "clip.tum")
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


# ----------------------------------------------------------------------------- evaluation defects


@pytest.fixture
def dataset(tmp_path):
    """A dataset root in the common layout: sequences 00, 01 (6 frames each) with poses."""
    root = tmp_path / "data"
    for k, seq in enumerate(["00", "01"]):
        for i, f in enumerate(_frames(6, 48, 64, seed=k)):
            write_image(root / "sequences" / seq / "image_2" / f"{i:06d}.png", f)
        write_times(root / "sequences" / seq / "times.txt", np.arange(6) * 0.1)
        T = np.tile(np.eye(4), (6, 1, 1))
        T[:, 2, 3] = np.arange(6) * 0.8
        write_poses(root, seq, T)
    return root


def test_run_writes_seq_txt_that_evaluate_finds(checkpoint, dataset, tmp_path, capsys):
    """Defect 5: `run` wrote trajectory.* whatever the input, so `evaluate --pred R` found no <seq>.txt;
    and a dataset root's sequences could not be run at once."""
    runs = tmp_path / "runs"
    assert main(["run", str(dataset), "--seqs", "00", "01", "--model", str(checkpoint), "--out", str(runs),
                 "--no-plot"]) == 0
    assert {"00.txt", "00.tum", "00_uncertainty.csv", "01.txt", "01.tum"} <= {p.name for p in runs.iterdir()}
    t, _ = read_tum(runs / "01.tum")
    np.testing.assert_allclose(t, np.arange(6) * 0.1, atol=1e-9)  # the sequence's times
    capsys.readouterr()
    assert main(["evaluate", "--gt", str(dataset / "poses"), "--pred", str(runs), "--out", str(tmp_path / "ev")]) == 0
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert list(m["sequences"]) == ["00", "01"] and m["mean"]["frames"] == 12
    # a single sequence folder is named after its sequence
    assert main(["run", str(dataset / "sequences" / "01"), "--model", str(checkpoint), "--out", str(tmp_path / "one"),
                 "--no-plot"]) == 0
    assert (tmp_path / "one" / "01.txt").is_file()
    assert main(["run", str(dataset), "--seqs", "07", "--model", str(checkpoint), "--out", str(runs)]) == 2
    assert "no sequence '07'" in capsys.readouterr().err


def test_run_gt_writes_metrics_json_with_align(checkpoint, dataset, tmp_path, capsys):
    out = tmp_path / "runs"
    assert main(["run", str(dataset), "--model", str(checkpoint), "--out", str(out), "--gt", str(dataset / "poses"),
                 "--align", "sim3", "--plot-format", "svg"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["align"] == "sim3" and list(m["sequences"]) == ["00", "01"]  # named after the sequences, not "run"
    assert m["inputs"]["name"] == "tiny" and m["inputs"]["sequences"]["00"]["matched"] == 6
    assert (out / "metrics.md").is_file() and (out / "00.svg").is_file() and (out / "eval" / "summary.svg").is_file()
    assert "align: sim3" in capsys.readouterr().out
    # one sequence against one ground-truth file
    single = tmp_path / "single"
    assert main(["run", str(dataset / "sequences" / "00"), "--model", str(checkpoint), "--out", str(single),
                 "--gt", str(dataset / "poses" / "00.txt"), "--no-plot"]) == 0
    assert list(json.loads((single / "metrics.json").read_text())["sequences"]) == ["00"]


def test_image_folder_reads_times_txt_and_honours_fps(tmp_path):
    """Defect 6: image folders got made-up 10 Hz times; --fps and a times.txt beside them were ignored."""
    seq = tmp_path / "06"
    folder = seq / "image_0"
    for i in (12, 13, 14):
        write_image(folder / f"{i:06d}.png", np.zeros((8, 8, 3), np.uint8))
    files = image_folder_frames(folder)
    t, where = folder_times(folder, files)
    assert "no times.txt" in where
    np.testing.assert_allclose(t, [0.0, 0.1, 0.2])
    np.testing.assert_allclose(folder_times(folder, files, fps=25)[0], [0.0, 0.04, 0.08])
    write_times(seq / "times.txt", np.arange(20) * 0.1036)  # the whole sequence's times, beside image_0/
    t, where = folder_times(folder, files)
    np.testing.assert_allclose(t, [12 * 0.1036, 13 * 0.1036, 14 * 0.1036], atol=1e-6)
    assert "by frame number" in where
    write_times(folder / "times.txt", [5.0, 5.1, 5.3])  # one per frame, in the folder: taken as they are
    np.testing.assert_allclose(folder_times(folder, files)[0], [5.0, 5.1, 5.3])
    np.testing.assert_allclose(folder_times(folder, files, fps=5)[0], [0.0, 0.2, 0.4])  # an explicit --fps wins
    write_times(folder / "times.txt", [1.0, 2.0])
    with pytest.raises(InputError, match="times.txt has 2 lines for 3 frames"):
        folder_times(folder, [folder / "a.png", folder / "b.png", folder / "c.png"])


def test_image_folder_mixing_kinds_is_an_error_unless_glob(tmp_path, checkpoint, capsys):
    folder = tmp_path / "mixed"
    for i in range(3):
        write_image(folder / f"cam-{i:02d}-color.png", np.full((48, 64, 3), 40 * i, np.uint8))
    for i in range(2):
        cv2 = pytest.importorskip("cv2")
        cv2.imwrite(str(folder / f"cam-{i:02d}.png"), np.full((48, 64), 60 * i, np.uint8))  # grey
    with pytest.raises(InputError, match=r"mixes 2 kinds of images: 3 x 'cam-#-color.png' \(64x48 colour"):
        image_folder_frames(folder)
    assert [p.name for p in image_folder_frames(folder, glob="*-color.png")] == [
        "cam-00-color.png", "cam-01-color.png", "cam-02-color.png"]
    assert len(image_folder_frames(folder, glob="cam-??.png")) == 2
    assert main(["run", str(folder), "--model", str(checkpoint), "--out", str(tmp_path / "o"), "--no-plot"]) == 2
    assert "--glob" in capsys.readouterr().err
    assert main(["run", str(folder), "--glob", "*-color.png", "--fps", "5", "--model", str(checkpoint),
                 "--out", str(tmp_path / "o"), "--no-plot"]) == 0
    t, _ = read_tum(tmp_path / "o" / "mixed.tum")
    np.testing.assert_allclose(t, [0.0, 0.2, 0.4])


def test_real_kitti06_folder_of_grey_and_colour_frames(shared_data):
    folder = shared_data / "real" / "kitti06"
    if not folder.is_dir():
        pytest.skip(f"real data folder not found: {folder}")
    with pytest.raises(InputError, match="mixes 2 kinds of images"):
        image_folder_frames(folder)
    files = image_folder_frames(folder, glob="*-color.png")
    assert [p.name for p in files] == ["kitti06-12-color.png", "kitti06-13-color.png", "kitti06-14-color.png"]
    t, where = folder_times(folder, files)  # times.txt of sequence 06, indexed by frame number
    assert "by frame number" in where and np.all(np.diff(t) > 0.09) and np.all(np.diff(t) < 0.11)


def test_colour_bars_have_no_offset_notation(checkpoint, tmp_path, monkeypatch):
    """Defect 7: the entropy colour bar read like '1e-6-2.228e-2' (offset notation)."""
    import matplotlib.figure

    pred = predict_frames(load_model(checkpoint), _frames())
    pred.entropy = -2.228e-2 + np.linspace(0, 3e-6, len(pred.entropy))  # a tiny spread around a large value
    seen = {}
    real_savefig = matplotlib.figure.Figure.savefig

    def savefig(fig, *a, **k):
        fig.canvas.draw()
        seen["offsets"] = [ax.yaxis.get_offset_text().get_text() for ax in fig.axes]
        seen["labels"] = [t.get_text() for t in fig.axes[-1].get_yticklabels()]
        return real_savefig(fig, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", savefig)
    plot_prediction(pred, tmp_path / "p.png")
    assert seen["offsets"] and all(o == "" for o in seen["offsets"]), seen
    plot_prediction(pred, tmp_path / "p.pdf", fmt="pdf")
    assert (tmp_path / "p.pdf").read_bytes()[:4] == b"%PDF"


def _prediction(n: int = 4, bad_key: str | None = None, bad_pair: int = 2):
    from xvo.infer import TrajectoryPrediction

    rel = np.tile(np.eye(4), (n, 1, 1))
    fisher, entropy = np.tile(np.eye(3) * 50, (n, 1, 1)), np.full(n, -6.0)
    arrays = {"pose": rel, "fisher": fisher, "entropy": entropy}
    if bad_key:
        arrays[bad_key].reshape(n, -1)[bad_pair, 0] = np.nan
    return TrajectoryPrediction(np.tile(np.eye(4), (n + 1, 1, 1)), rel, fisher, entropy, np.zeros((n, 3)))


@pytest.mark.parametrize("key", ["pose", "fisher", "entropy"])
def test_checked_prediction_names_the_checkpoint_and_the_first_bad_pair(key):
    """One check of the model's outputs for xvo run, xvo label and the library alike."""
    from xvo.errors import InputError
    from xvo.infer import checked_prediction

    good = _prediction()
    assert checked_prediction(lambda: good, "clip.mp4", "m.safetensors") is good
    assert checked_prediction(lambda: (good, {"ms": 1.0}), "clip.mp4", "m.safetensors")[1] == {"ms": 1.0}
    with pytest.raises(InputError, match=rf"m\.safetensors: the model gives a non-finite {key} on clip\.mp4, pair 2 "
                                         r"\(1 of 4 pairs\)"):
        checked_prediction(lambda: _prediction(bad_key=key), "clip.mp4", "m.safetensors")


def test_checked_prediction_turns_a_failed_svd_into_one_line():
    from xvo.errors import InputError
    from xvo.infer import checked_prediction

    def svd_of_nan():
        np.linalg.svd(np.full((3, 3), np.nan))
        raise np.linalg.LinAlgError("SVD did not converge")  # NumPy may return NaN instead of raising

    with pytest.raises(InputError, match=r"t\.pt: teacher t gives non-finite outputs on sequence 00 \(LinAlgError\)"):
        checked_prediction(svd_of_nan, "sequence 00", "t.pt", "teacher t")
