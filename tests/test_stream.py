"""The streaming odometry (xvo.stream): equal to `xvo run`, constant memory, clear errors."""

from __future__ import annotations

import collections
import gc
import resource
import threading
import tracemalloc
import warnings

import numpy as np
import pytest
import torch

from xvo.cli import main
from xvo.errors import InputError
from xvo.layout import read_image, write_image
from xvo.model import build_model, load_model, model_config
from xvo.stream import Odometry, PairStream, prefetch
from xvo.trajectory import read_kitti


def _frames(n, h=48, w=64, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (h, w + 3 * n, 3), dtype=np.uint8)
    noise = rng.integers(0, 30, (n, h, w, 3), dtype=np.uint8)
    return [np.ascontiguousarray(base[:, 3 * k : 3 * k + w]) + noise[k] for k in range(n)]  # panning, noisy


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"
    build_model(model_config("small", overrides=["input_size=[48,80]"])).save(path)
    return path


def test_odometry_equals_xvo_run(checkpoint, tmp_path):
    frames = _frames(9)
    folder = tmp_path / "frames"
    for k, f in enumerate(frames):
        write_image(folder / f"{k:04d}.png", f)
    assert main(["run", str(folder), "--model", str(checkpoint), "--out", str(tmp_path / "o"), "--no-plot",
                 "--batch", "3", "--quiet"]) == 0
    run_poses = read_kitti(tmp_path / "o" / "frames.txt")
    rows = (tmp_path / "o" / "frames_uncertainty.csv").read_text().splitlines()[1:]
    run_entropy = np.array([float(r.split(",")[5]) for r in rows])

    odo = Odometry(load_model(checkpoint))
    steps = [odo.push(read_image(folder / f"{k:04d}.png"), t=0.1 * k) for k in range(9)]
    assert steps[0].relative is None and steps[0].entropy is None
    np.testing.assert_allclose(steps[0].pose, np.eye(4))
    poses = np.stack([s.pose for s in steps])
    assert np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).min() > 1e-6  # it moves
    np.testing.assert_allclose(poses, run_poses, atol=1e-5)
    np.testing.assert_allclose([s.entropy for s in steps[1:]], run_entropy, atol=2e-6)
    np.testing.assert_allclose(steps[-1].pose, steps[-2].pose @ steps[-1].relative, atol=1e-12)
    assert odo.frames == 9 and odo.latency["pairs"] == 8 and 0 < odo.latency["mean_s"] <= odo.latency["max_s"]
    assert all(s.latency_s > 0 for s in steps) and steps[3].index == 3 and steps[3].time == pytest.approx(0.3)


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def _live_tensors() -> collections.Counter:
    gc.collect()
    with warnings.catch_warnings():  # isinstance on torch's deprecated module attributes warns
        warnings.simplefilter("ignore")
        return collections.Counter((tuple(o.shape), o.dtype) for o in gc.get_objects() if isinstance(o, torch.Tensor))


def test_odometry_memory_is_constant():
    """Over 400 frames (a 10,000-frame run is in docs/benchmarks.md): after a warm-up, no live
    tensor, no resident memory and (over a window, tracemalloc) no Python or NumPy memory is
    added per frame."""
    torch.manual_seed(0)
    net = build_model(model_config("small", overrides=["input_size=[48,80]", "encoder.md1=1", "encoder.dense=[8,8]",
                                                "encoder.context=[8]", "transformer.depth=1",
                                                "encoder.pyramid=[4,4,4,4,4,4]"])).eval()
    odo = Odometry(net)
    frames = _frames(16, 24, 40)
    k = 0

    def push(n: int):
        nonlocal k
        for _ in range(n):
            step = odo.push(frames[k % 16], t=k / 10)
            k += 1
        return step

    push(50)
    tensors, rss = _live_tensors(), _rss_mib()
    push(260)
    tracemalloc.start()
    push(30)  # torch's first small allocations under tracing settle
    before, _ = tracemalloc.get_traced_memory()
    step = push(60)
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert step.index == 399 and odo.latency["pairs"] == 399
    added = _live_tensors() - tensors
    assert sum(added.values()) <= 8, added  # the last step's outputs; one kept per push would be 350 more
    assert _rss_mib() - rss < 6  # one leaked input tensor per push would be 350 x 45 KiB = 15 MiB
    assert grown < 8 * 1024, f"{grown} bytes of Python/NumPy memory added over 60 frames"  # a kept pose: 14 KiB


def test_odometry_errors(checkpoint):
    odo = Odometry(load_model(checkpoint))
    odo.push(_frames(1)[0], t=1.0)
    with pytest.raises(InputError, match="times must increase"):
        odo.push(_frames(1)[0], t=1.0)
    with pytest.raises(InputError, match="differs from the stream's first frame"):
        odo.push(np.zeros((30, 40, 3), np.uint8))
    with pytest.raises(InputError, match=r"one \(H, W, 3\) frame"):
        odo.push(np.zeros((2, 48, 64, 3), np.uint8))
    with pytest.raises(InputError, match="uint8"):
        odo.push(np.zeros((48, 64, 3), np.float32))
    with pytest.raises(InputError, match="precision must be one of"):
        Odometry(load_model(checkpoint), precision="fp8")
    odo.reset()
    assert odo.push(np.zeros((30, 40, 3), np.uint8)).relative is None  # a new stream, a new size


def test_pair_stream_carries_the_previous_frame(checkpoint):
    net = load_model(checkpoint)
    frames = np.stack(_frames(6, seed=2))
    stream = PairStream(net)
    first, rest = stream.push(frames[:2]), stream.push(frames[2:])
    assert len(first) == 1 and len(rest) == 4
    ref = net.predict_pairs(frames[:-1], frames[1:])
    np.testing.assert_allclose(np.concatenate([first.pose, rest.pose]), ref.pose, atol=1e-5)
    stream.reset()
    assert stream.push(frames[:1]) is None and not PairStream(net).has_previous


def _pose6(pred) -> np.ndarray:
    return np.concatenate([pred.translation, pred.euler], 1)


@pytest.mark.parametrize("name", ["small", "plain-cnn"])  # frame-feature reuse, and whole pairs
def test_mirror_stream_averages_the_pair_and_its_mirror(name):
    torch.manual_seed(1)
    net = build_model(model_config(name, overrides=["input_size=[48,80]"])).eval()
    frames = np.stack(_frames(7, seed=3))
    mirrored = np.ascontiguousarray(frames[:, :, ::-1])
    stream = PairStream(net, mirror=True)
    got = [stream.push(frames[:3]), stream.push(frames[3:])]  # the carried frame of both streams
    pose6 = np.concatenate([_pose6(g) for g in got])
    fisher = np.concatenate([g.fisher for g in got])
    plain, flip = net.predict_pairs(frames[:-1], frames[1:]), net.predict_pairs(mirrored[:-1], mirrored[1:])
    signs = np.array([-1, 1, 1, 1, -1, -1])
    np.testing.assert_allclose(pose6, 0.5 * (_pose6(plain) + signs * _pose6(flip)), atol=2e-5)
    F = np.diag([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(fisher, 0.5 * (plain.fisher + F @ flip.fisher @ F), rtol=1e-4, atol=1e-4)
    # an untrained network is not mirror-symmetric: the average differs from either view
    assert np.abs(_pose6(plain) - signs * _pose6(flip)).max() > 1e-3
    # ... and the averaged prediction is: mirrored frames give exactly the mirrored motion
    back = PairStream(net, mirror=True).push(mirrored)
    np.testing.assert_allclose(_pose6(back) * signs, pose6, atol=2e-5)
    np.testing.assert_allclose(F @ back.fisher @ F, fisher, rtol=1e-4, atol=1e-4)
    # entropy and spread are those of the averaged parameter
    from xvo import fisher as mf
    np.testing.assert_allclose(np.concatenate([g.entropy for g in got]), mf.entropy(torch.from_numpy(fisher)).numpy(),
                               atol=1e-6)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("n", [1, 5])
def test_mirror_average_of_a_mirror_symmetric_prediction_is_itself(dtype, n):
    from xvo.model import mirror_average
    from xvo.model.network import MIRROR_SIGNS

    rng = np.random.default_rng(n)
    pose6 = rng.normal(size=(n, 6)).astype(dtype)
    A = (rng.normal(size=(n, 3, 3)) * 3).astype(dtype)
    F = np.diag([-1.0, 1.0, 1.0]).astype(dtype)
    out = mirror_average({"pose6": pose6, "fisher": A}, {"pose6": pose6 * MIRROR_SIGNS, "fisher": F @ A @ F})
    np.testing.assert_allclose(out["pose6"], pose6, rtol=1e-6)
    np.testing.assert_allclose(out["fisher"], A, rtol=1e-6)
    assert out["entropy"].shape == (n,) and out["spread"].shape == (n, 3)
    with pytest.raises(ValueError, match="mirrored"):
        mirror_average({"pose6": pose6, "fisher": A}, {"pose6": pose6[:0], "fisher": A[:0]})


def test_run_mirror_equals_live_odometry_mirror(checkpoint, tmp_path):
    frames = _frames(6, seed=4)
    folder = tmp_path / "frames"
    for k, f in enumerate(frames):
        write_image(folder / f"{k:04d}.png", f)
    for flag, out in (([], "plain"), (["--mirror"], "mirror")):
        assert main(["run", str(folder), "--model", str(checkpoint), "--out", str(tmp_path / out), "--no-plot",
                     "--batch", "2", "--quiet", *flag]) == 0
    plain, mirror = read_kitti(tmp_path / "plain" / "frames.txt"), read_kitti(tmp_path / "mirror" / "frames.txt")
    assert np.abs(plain[:, :3, 3] - mirror[:, :3, 3]).max() > 1e-4  # --mirror changes the prediction
    odo = Odometry(load_model(checkpoint), mirror=True)
    live = np.stack([odo.push(read_image(folder / f"{k:04d}.png")).pose for k in range(6)])
    np.testing.assert_allclose(live, mirror, atol=1e-5)


def test_a_model_with_test_time_mirror_runs_mirrored_unless_told_otherwise(tmp_path):
    """``test_time_mirror`` in a checkpoint's config: ``xvo run`` without a flag averages each pair
    with its mirror (as ``--mirror``), ``--no-mirror`` reads each pair once; the stream the same."""
    torch.manual_seed(0)
    path = tmp_path / "mirrored.safetensors"
    build_model(model_config("small", overrides=["input_size=[48,80]", "test_time_mirror=true"])).save(path)
    frames = _frames(5, seed=6)
    folder = tmp_path / "frames"
    for k, f in enumerate(frames):
        write_image(folder / f"{k:04d}.png", f)
    got = {}
    for flag in ("", "--mirror", "--no-mirror"):
        out = tmp_path / (flag or "default")
        assert main(["run", str(folder), "--model", str(path), "--out", str(out), "--no-plot", "--quiet",
                     *([flag] if flag else [])]) == 0
        got[flag] = read_kitti(out / "frames.txt")
    np.testing.assert_allclose(got[""], got["--mirror"], atol=1e-6)
    assert np.abs(got[""][:, :3, 3] - got["--no-mirror"][:, :3, 3]).max() > 1e-4
    model = load_model(path)
    assert PairStream(model).mirror and not PairStream(model, mirror=False).mirror


def test_prefetch_keeps_order_and_raises_the_producers_error():
    assert list(prefetch(iter(range(50)), depth=3)) == list(range(50))

    def broken():
        yield 1
        raise InputError("cannot read frame 2")

    got = []
    with pytest.raises(InputError, match="frame 2"):
        for x in prefetch(broken()):
            got.append(x)
    assert got == [1]
    it = prefetch(iter(range(1000)), depth=2)
    assert next(it) == 0
    it.close()  # the consumer stops early: the thread ends
    assert not any(t.name == "xvo-prefetch" and t.is_alive() for t in threading.enumerate())
