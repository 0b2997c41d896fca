"""Frame-stream inference: each frame's stage-1 features computed once, and a live odometry object.

Frame t is the second image of pair t-1 and the first of pair t, so the part of the flow
encoder that sees one frame alone (the stage-1 feature pyramid, about a fifth of the
network's cost) is computed once per frame and carried over to the next pair:
a sequence of N frames computes N pyramids, not 2 (N - 1). :class:`PairStream` does this
for batches of frames (``xvo.infer.predict_frames``, ``xvo run``, ``xvo label``);
:class:`Odometry` is fed one frame at a time for live use and keeps constant memory (the
previous frame's tensors and the current pose, nothing per frame).

>>> import numpy as np
>>> from xvo.model import build_model, model_config
>>> net = build_model(model_config("small", overrides=["input_size=[48,80]"])).eval()
>>> odo = Odometry(net)
>>> rng = np.random.default_rng(0)
>>> first = odo.push(rng.integers(0, 256, (60, 100, 3), dtype=np.uint8), t=0.0)
>>> first.relative is None, first.pose.shape
(True, (4, 4))
>>> step = odo.push(rng.integers(0, 256, (60, 100, 3), dtype=np.uint8), t=0.1)
>>> step.index, step.relative.shape, step.fisher.shape, step.entropy <= 0
(1, (4, 4), (3, 3), True)
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from .errors import InputError

if TYPE_CHECKING:
    import torch

    from .model import PairPrediction, PoseNetwork

T = TypeVar("T")


class PairStream:
    """Consecutive-pair inference over a stream of uint8 RGB frames of one size.

    Each :meth:`push` of K frames predicts the K pairs (previous frame, frames[0]), (frames[0],
    frames[1]), ... (K - 1 pairs on the first push), computing the K frames' stage-1 pyramids
    in one batch and reusing the previous frame's. Models without the flow encoder (the
    plain-CNN peer) run on whole pairs instead. In float32, outputs equal ``model.predict_pairs``
    on the same pairs (to float32 rounding: batching changes the order of sums).

    ``precision``: ``auto`` (bf16 autocast where the hardware computes bf16 natively, float32
    elsewhere), ``float32`` or ``bf16``, as :func:`xvo.model.runtime.resolve_precision` decides
    for the model's input size; :attr:`precision` holds the choice. ``mirror=True`` also predicts
    every pair mirrored left-right and averages the two predictions
    (:func:`xvo.model.mirror_average`): a test-time augmentation for models trained with mirrored
    flips, at twice the cost, that cancels the part of the error that is not mirror-symmetric
    (``None``: the model's ``test_time_mirror``, on for the shipped model). On
    the CPU, at large inputs, the activations and the convolution weights are channels-last
    (:mod:`xvo.model.runtime`: the same outputs, faster), and in bf16 the convolution and linear
    weights outside the float32 head are held as bf16 copies (what autocast would cast them to on
    every frame); the weights stay so from the first push until :meth:`close` (or the end of a
    ``with`` block), so the model is not for other use meanwhile."""

    def __init__(self, model: PoseNetwork, precision: str = "auto", mirror: bool | None = None):
        from .model.runtime import resolve_precision, use_channels_last

        p = next(model.parameters())
        self.channels_last = use_channels_last(p.device, model.config.input_size)
        self.model = model
        self.device = p.device
        self.precision = resolve_precision(precision, p.device, model.config.input_size)
        self.reuse = model.reuses_frame_features
        self.mirror = model.config.test_time_mirror if mirror is None else bool(mirror)
        self._layout: contextlib.ExitStack | None = None
        self.reset()

    def close(self) -> None:
        """Give the model back its weights' layout and float32 tensors (kept converted between
        pushes: converting the ``paper`` weights costs ~0.1 s). The stream still works after it."""
        if self._layout is not None:
            self._layout.close()
            self._layout = None

    def __enter__(self) -> PairStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def reset(self) -> None:
        """Forget the previous frame: the next push starts a new sequence."""
        # the last frame (and its pyramid) of the plain stream and, with ``mirror``, of the mirrored one
        self._carry: dict[str, tuple[torch.Tensor, list[torch.Tensor] | None]] = {}
        self._shape: tuple[int, ...] | None = None

    @property
    def has_previous(self) -> bool:
        return bool(self._carry)

    def push(self, frames: Any) -> PairPrediction | None:
        """uint8 frames (K, H, W, 3) or one (H, W, 3) -> a :class:`~xvo.model.PairPrediction` of the
        pairs they end, or ``None`` when there is none yet (the first frame of a sequence)."""
        from .model.frames import as_frames
        from .model.network import mirror_average, pair_prediction
        from .model.runtime import (
            channels_last_weights,
            inference_context,
            lower_precision_weights,
            to_channels_last,
        )

        try:
            a = as_frames(frames)
        except ValueError as e:
            raise InputError(str(e)) from None
        if self._shape is None:
            self._shape = a.shape[1:]
        elif a.shape[1:] != self._shape:
            raise InputError(f"frame size {a.shape[2]}x{a.shape[1]} differs from the stream's first frame's "
                             f"{self._shape[1]}x{self._shape[0]}")
        model = self.model
        was_training = model.training
        model.eval()
        try:
            x = model.prepare_frames(a)  # (K, 3, h, w): each frame resized once
            if self.channels_last:
                x = to_channels_last(x)
            if (self.channels_last or self.precision == "bf16") and self._layout is None:
                # weights in the stream's layout and precision once, not once a frame
                self._layout = contextlib.ExitStack()
                self._layout.enter_context(channels_last_weights(model, self.channels_last))
                if self.precision == "bf16":
                    self._layout.enter_context(lower_precision_weights(model))
            with inference_context(self.device, self.precision):
                arrays = self._pairs(x, "plain")
                if self.mirror:
                    xm = x.flip(-1)
                    mirrored = self._pairs(to_channels_last(xm) if self.channels_last else xm, "mirrored")
                    arrays = None if arrays is None else mirror_average(arrays, mirrored)
        finally:
            model.train(was_training)
        return None if arrays is None else pair_prediction(arrays, model.config)

    def _pairs(self, x: torch.Tensor, key: str) -> dict[str, np.ndarray] | None:
        """The pairs that the (K, 3, h, w) frames ``x`` end, after the carried last frame of stream
        ``key``, as :meth:`PoseNetwork.pair_arrays`; None when there is no pair yet."""
        import torch

        model = self.model
        prev = self._carry.get(key)
        if self.reuse:
            pyr = model.frame_pyramid(x)
            if prev is not None:
                x = torch.cat((prev[0], x))
                pyr = [torch.cat((q, p)) for q, p in zip(prev[1], pyr, strict=True)]
            out = None
            if len(x) >= 2:
                out = model.forward_pyramids(x[:-1], x[1:], [p[:-1] for p in pyr], [p[1:] for p in pyr], aux=False)
            # copies, not views: a view would keep the whole batch's storage alive
            self._carry[key] = (x[-1:].clone(), [p[-1:].clone() for p in pyr])
        else:
            if prev is not None:
                x = torch.cat((prev[0], x))
            out = model(torch.cat((x[:-1], x[1:]), 1), aux=False) if len(x) >= 2 else None
            self._carry[key] = (x[-1:].clone(), None)
        return None if out is None else model.pair_arrays(out)


@dataclass
class OdometryStep:
    """What :meth:`Odometry.push` returns for one frame. Pair fields are ``None`` on the first frame."""

    index: int
    """Frame number in the stream (0 for the first)."""
    time: float | None
    """The frame's time (s) as pushed."""
    pose: np.ndarray
    """(4, 4) camera-to-world of this frame, the first frame being the identity (the accumulated trajectory)."""
    relative: np.ndarray | None
    """(4, 4) T_rel of the pair (previous frame, this frame)."""
    translation: np.ndarray | None
    """(3,) metres of that pair."""
    euler: np.ndarray | None
    """(3,) degrees (x, y, z), R = Rz @ Ry @ Rx."""
    fisher: np.ndarray | None
    """(3, 3) matrix-Fisher A of the pair's rotation."""
    entropy: float | None
    """Nats (0 = uniform on SO(3); lower = more confident)."""
    spread: np.ndarray | None
    """(3,) per-axis angular spread in degrees."""
    latency_s: float
    """Seconds this push took (preprocessing, network, uncertainty, integration)."""
    translation_sigma: float | None = None
    """Metres: the std of the pair's translation error the model expects (models with
    ``head.translation_sigma``)."""


class Odometry:
    """Live visual odometry: push one frame at a time, get the newest relative pose, the current
    camera pose and the rotation uncertainty.

    Memory is constant: the previous frame's image and stage-1 pyramid and the current pose are
    all it keeps (collect the returned steps to keep a trajectory). Outputs equal
    ``xvo.infer.predict_frames`` (and ``xvo run``) on the same frames.

    ``latency`` holds the running statistics of :attr:`OdometryStep.latency_s` (count, mean,
    max, last) over the pairs, for reporting. ``model=None``: the model the package ships
    (:mod:`xvo.model.default`)."""

    def __init__(self, model: PoseNetwork | None = None, precision: str = "auto", mirror: bool | None = None):
        if model is None:
            from .model import load_model

            model = load_model()
        self._stream = PairStream(model, precision, mirror=mirror)
        self.reset()

    @property
    def precision(self) -> str:
        return self._stream.precision

    def close(self) -> None:
        """Give the model back its weight layout (see :class:`PairStream`); pushing again is allowed."""
        self._stream.close()

    def __enter__(self) -> Odometry:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def reset(self) -> None:
        """Start a new trajectory: the next frame is frame 0, at the identity."""
        self._stream.reset()
        self.pose = np.eye(4)
        self.frames = 0
        self.latency = {"pairs": 0, "mean_s": 0.0, "max_s": 0.0, "last_s": 0.0}
        self._last_time: float | None = None

    def push(self, frame: np.ndarray, t: float | None = None) -> OdometryStep:
        """One uint8 (H, W, 3) RGB frame (any size, the stream's first frame's) at time ``t`` (s)."""
        frame = np.asarray(frame)
        if frame.ndim != 3:
            raise InputError(f"Odometry.push: expected one (H, W, 3) frame, got shape {frame.shape}")
        if t is not None:
            t = float(t)
            if self._last_time is not None and not t > self._last_time:
                raise InputError(f"Odometry.push: frame times must increase, got {t} after {self._last_time}")
            self._last_time = t
        start = time.perf_counter()
        p = self._stream.push(frame)
        index = self.frames
        self.frames += 1
        if p is None:
            return OdometryStep(index, t, self.pose.copy(), None, None, None, None, None, None,
                                time.perf_counter() - start)
        self.pose = self.pose @ p.pose[0]
        latency = time.perf_counter() - start
        s = self.latency
        s["pairs"] += 1
        s["mean_s"] += (latency - s["mean_s"]) / s["pairs"]
        s["max_s"] = max(s["max_s"], latency)
        s["last_s"] = latency
        sigma = None if p.translation_sigma is None else float(p.translation_sigma[0])
        return OdometryStep(index, t, self.pose.copy(), p.pose[0], p.translation[0], p.euler[0], p.fisher[0],
                            float(p.entropy[0]), p.spread[0], latency, sigma)


def prefetch(items: Iterable[T], depth: int = 4) -> Iterator[T]:
    """Iterate ``items`` in a background thread, ``depth`` ahead: frame decoding (which releases
    the GIL) overlaps the network. Exceptions of the producer are raised here, in order."""
    if depth < 1:
        yield from items
        return
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def put(entry: tuple) -> bool:  # False once the consumer has stopped
        while not stop.is_set():
            try:
                q.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put((item, None)):
                    return
            put((done, None))
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            put((done, e))

    thread = threading.Thread(target=produce, name="xvo-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            item, err = q.get()
            if item is done:
                if err is not None:
                    raise err
                return
            yield item
    finally:
        stop.set()
        thread.join(timeout=5)


__all__ = ["Odometry", "OdometryStep", "PairStream", "prefetch"]
