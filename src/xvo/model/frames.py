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


__all__ = ["as_frames", "resize_frames"]
