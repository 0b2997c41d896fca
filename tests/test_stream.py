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
from xvo.model import XVO, model_config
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
    XVO(model_config("small", overrides=["input_size=[48,80]"])).save(path)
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

    odo = Odometry(XVO.from_pretrained(checkpoint))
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
    net = XVO(model_config("small", overrides=["input_size=[48,80]", "encoder.md1=1", "encoder.dense=[8,8]",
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
    odo = Odometry(XVO.from_pretrained(checkpoint))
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
        Odometry(XVO.from_pretrained(checkpoint), precision="fp8")
    odo.reset()
    assert odo.push(np.zeros((30, 40, 3), np.uint8)).relative is None  # a new stream, a new size


def test_pair_stream_carries_the_previous_frame(checkpoint):
    net = XVO.from_pretrained(checkpoint)
    frames = np.stack(_frames(6, seed=2))
    stream = PairStream(net)
    first, rest = stream.push(frames[:2]), stream.push(frames[2:])
    assert len(first) == 1 and len(rest) == 4
    ref = net.predict_pairs(frames[:-1], frames[1:])
    np.testing.assert_allclose(np.concatenate([first.pose, rest.pose]), ref.pose, atol=1e-5)
    stream.reset()
    assert stream.push(frames[:1]) is None and not PairStream(net).has_previous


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
