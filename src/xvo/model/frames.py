"""Frames as the networks take them: NumPy uint8 RGB frames checked and resized to the input size."""

from __future__ import annotations

from typing import Any

import numpy as np


def as_frames(x: Any) -> np.ndarray:
    """uint8 (H, W, 3), (N, H, W, 3) or a list of (H, W, 3) -> (N, H, W, 3) uint8."""
    if isinstance(x, (list, tuple)):
        x = np.stack([np.asarray(f) for f in x])
    x = np.asarray(x)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"predict: expected RGB frames (H, W, 3) or (N, H, W, 3), got shape {x.shape}")
    if x.dtype != np.uint8:
        raise ValueError(f"predict: expected uint8 frames, got {x.dtype}")
    return x


def resize_frames(frames: np.ndarray, h: int, w: int, fit: str = "stretch") -> np.ndarray:
    """(N, H, W, 3) -> (N, h, w, 3); ``fit="crop"`` takes each frame's centred band of the aspect
    ratio of (h, w) first (square pixels, as :func:`xvo.data.augment.fit_window` in training)."""
    import cv2

    n, fh, fw, _ = frames.shape
    if fit == "crop":
        bh, bw = min(fh, int(round(fw * h / w))), min(fw, int(round(fh * w / h)))
        y0, x0 = (fh - bh) // 2, (fw - bw) // 2
        frames, fh, fw = frames[:, y0 : y0 + bh, x0 : x0 + bw], bh, bw
    if (fh, fw) == (h, w):
        return frames
    interp = cv2.INTER_AREA if fh * fw > h * w else cv2.INTER_LINEAR
    return np.stack([cv2.resize(f, (w, h), interpolation=interp) for f in frames])


def centre_crop(frames: list[np.ndarray], fraction: float, K: np.ndarray | None = None
                ) -> tuple[list[np.ndarray], np.ndarray | None]:
    """The central ``fraction`` of each (H, W, ...) frame in width and height, and the (3, 3)
    intrinsics ``K`` of the crop (None without ``K``): the same view through a lens of 1 / fraction
    times the focal length, the test of a calibration-free model on real pixels.

    >>> crop, Kc = centre_crop([np.zeros((10, 20, 3), np.uint8)], 0.6, np.diag([50.0, 50.0, 1.0]))
    >>> crop[0].shape, float(Kc[0, 2]), float(Kc[0, 0])  # the principal point moves, the focal length stays
    ((6, 12, 3), -4.0, 50.0)
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"centre_crop: fraction must lie in (0, 1], got {fraction}")
    h, w = frames[0].shape[:2]
    ch, cw = int(round(h * fraction)), int(round(w * fraction))
    y0, x0 = (h - ch) // 2, (w - cw) // 2
    Kc = None
    if K is not None:
        Kc = np.array(K, np.float64, copy=True)
        Kc[0, 2] -= x0
        Kc[1, 2] -= y0
    return [np.ascontiguousarray(f[y0 : y0 + ch, x0 : x0 + cw]) for f in frames], Kc


__all__ = ["as_frames", "centre_crop", "resize_frames"]
