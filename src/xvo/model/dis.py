"""OpenCV's DIS optical flow (Kroeger et al., ECCV 2016) on batches of grey frames.

One place for the classical flow that the ``flow-cnn`` network reads as its input and that
``xvo label --aux flow`` writes as labels. DIS needs no weights and, being a local patch search
with variational refinement, behaves alike on synthetic and real pixels, which is why a pose
network trained on its output in the synthetic world keeps reading rotation on real frames
(docs/method.md, "Reading real video").

>>> import numpy as np
>>> g1 = np.random.default_rng(0).integers(0, 255, (1, 48, 64), dtype=np.uint8)
>>> g2 = np.roll(g1, 2, axis=2)  # the picture moves 2 px to the right
>>> flow = dis_flow(g1, g2)
>>> flow.shape, bool(abs(np.median(flow[0, 8:-8, 8:-8, 0]) - 2.0) < 0.2)
((1, 48, 64, 2), True)
"""

from __future__ import annotations

import threading

import numpy as np

from ..errors import InputError

PRESETS = ("ultrafast", "fast", "medium")
_local = threading.local()  # cv2 objects are neither picklable nor shared safely between threads


def dis_instance(preset: str):
    """This thread's DIS object of ``preset`` (an unknown preset is an InputError naming the known ones)."""
    import cv2

    cache = _local.__dict__.setdefault("dis", {})
    if preset not in cache:
        codes = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                 "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}
        if preset not in codes:
            raise InputError(f"DIS preset {preset!r}: use one of {list(PRESETS)}")
        cache[preset] = cv2.DISOpticalFlow_create(codes[preset])
    return cache[preset]


def dis_flow(grey1: np.ndarray, grey2: np.ndarray, preset: str = "medium") -> np.ndarray:
    """(B, H, W) uint8 grey frames -> (B, H, W, 2) float32 flow (dx, dy) in pixels from frame 1 to 2."""
    if grey1.shape != grey2.shape or grey1.ndim != 3 or grey1.dtype != np.uint8 or grey2.dtype != np.uint8:
        raise ValueError(f"dis_flow: two (B, H, W) uint8 batches of one shape, got {grey1.shape} {grey1.dtype} "
                         f"and {grey2.shape} {grey2.dtype}")
    dis = dis_instance(preset)
    out = np.empty(grey1.shape + (2,), np.float32)
    for b in range(len(grey1)):
        out[b] = dis.calc(np.ascontiguousarray(grey1[b]), np.ascontiguousarray(grey2[b]), None)
    return out


def rgb_to_grey(frames: np.ndarray) -> np.ndarray:
    """(B, H, W, 3) uint8 RGB -> (B, H, W) uint8 grey (OpenCV's RGB2GRAY, ITU-R 601 weights)."""
    import cv2

    return np.stack([cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2GRAY) for f in frames])


__all__ = ["PRESETS", "dis_flow", "dis_instance", "rgb_to_grey"]
