"""Training augmentation of the paper (docs/method.md), the same on both frames and every label.

With probability ``crop_prob`` a window of ``k H x k W`` (k ~ U(crop_min, crop_max), position
uniform) is cut from the frames and resized to the input size, which simulates other camera
intrinsics. The *same* window, given as fractions of the frame, is applied to every dense label
at that label's own resolution, keeping the label geometry right:

- images: bilinear (area averaging when shrinking more than 2x), cv2, pixel-centre aligned;
- flow: sampled at the nearest source pixel, u scaled by ``out_w / crop_w``, v by
  ``out_h / crop_h`` (pixels of the output grid), its valid map sampled the same way;
- masks and depth: nearest source pixel (depth in metres is unchanged by a crop or a resize).

Nearest sampling uses pixel centres: output pixel ``p`` reads source pixel
``floor((p + 0.5) * crop / out)``, so labels stay aligned with the images to sub-pixel accuracy.

An optional horizontal flip (``flip_prob``) mirrors images and labels and the pose label with
them (tx, yaw and roll negated: R -> F R F, t -> F t, F = diag(-1, 1, 1)); flow u is negated and
the stereo audio channels are swapped. The relative-pose label is unchanged by crop and resize.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

F3 = np.diag([-1.0, 1.0, 1.0])


@dataclass
class AugmentConfig:
    """Augmentation settings (``crop_prob`` 0.7 and k in [0.7, 1] are the paper's)."""

    crop_prob: float = 0.7
    crop_min: float = 0.7
    crop_max: float = 1.0
    flip_prob: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.crop_prob <= 1.0 or not 0.0 <= self.flip_prob <= 1.0:
            raise ValueError("crop_prob and flip_prob must lie in [0, 1]")
        if not 0.0 < self.crop_min <= self.crop_max <= 1.0:
            raise ValueError(f"need 0 < crop_min <= crop_max <= 1, got {self.crop_min}, {self.crop_max}")


@dataclass(frozen=True)
class Window:
    """A crop window as fractions of the frame (top, left, height, width) and a flip flag."""

    top: float = 0.0
    left: float = 0.0
    height: float = 1.0
    width: float = 1.0
    flip: bool = False

    def pixels(self, H: int, W: int) -> tuple[int, int, int, int]:
        """The window in pixels of an (H, W) array: (y0, x0, h, w), at least 1 x 1, inside."""
        h = min(H, max(1, int(round(self.height * H))))
        w = min(W, max(1, int(round(self.width * W))))
        y0 = min(H - h, max(0, int(round(self.top * H))))
        x0 = min(W - w, max(0, int(round(self.left * W))))
        return y0, x0, h, w


FULL = Window()


def sample_window(rng: np.random.Generator, cfg: AugmentConfig | None) -> Window:
    """Draw the window for one pair (always the same number of draws, for reproducibility)."""
    u = rng.random(5)
    if cfg is None:
        return FULL
    flip = bool(u[4] < cfg.flip_prob)
    if u[0] >= cfg.crop_prob:
        return Window(flip=flip)
    k = cfg.crop_min + (cfg.crop_max - cfg.crop_min) * u[1]
    return Window(top=(1 - k) * u[2], left=(1 - k) * u[3], height=k, width=k, flip=flip)


def _nearest_index(start: int, crop: int, out: int) -> np.ndarray:
    idx = np.floor((np.arange(out) + 0.5) * (crop / out)).astype(np.int64)
    return start + np.minimum(idx, crop - 1)


def warp_nearest(arr: np.ndarray, win: Window, size: tuple[int, int]) -> np.ndarray:
    """Crop ``arr`` (H, W, ...) to ``win`` and resize to ``size`` = (h, w) by nearest pixel centre."""
    H, W = arr.shape[:2]
    y0, x0, ch, cw = win.pixels(H, W)
    rows = _nearest_index(y0, ch, size[0])
    cols = _nearest_index(x0, cw, size[1])
    if win.flip:
        cols = cols[::-1]
    # two 1-D takes: about twice as fast as one broadcast 2-D fancy index
    return arr.take(rows, axis=0).take(cols, axis=1)


def warp_image(img: np.ndarray, win: Window, size: tuple[int, int]) -> np.ndarray:
    """Crop an image (H, W, C) to ``win`` and resize to ``size`` = (h, w) (area / bilinear)."""
    import cv2

    H, W = img.shape[:2]
    y0, x0, ch, cw = win.pixels(H, W)
    crop = img[y0 : y0 + ch, x0 : x0 + cw]
    h, w = size
    if (ch, cw) != (h, w):
        # area averaging only pays off (against aliasing) beyond 2x shrinking; it is ~3x slower
        interp = cv2.INTER_AREA if (2 * h < ch and 2 * w < cw) else cv2.INTER_LINEAR
        crop = cv2.resize(crop, (w, h), interpolation=interp)
        if crop.ndim == 2 and img.ndim == 3:
            crop = crop[:, :, None]
    if win.flip:
        return cv2.flip(crop, 1).reshape(crop.shape) if crop.dtype == np.uint8 else np.ascontiguousarray(crop[:, ::-1])
    return np.ascontiguousarray(crop)


def warp_flow(flow: np.ndarray, valid: np.ndarray, win: Window, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Crop + resize forward flow (H, W, 2) in pixels and its valid map (H, W) to ``size``.

    The vectors are rescaled to the output grid (u * w / crop_w, v * h / crop_h); a flip
    negates u."""
    H, W = flow.shape[:2]
    _, _, ch, cw = win.pixels(H, W)
    scale = np.array([(-1.0 if win.flip else 1.0) * size[1] / cw, size[0] / ch], dtype=np.float32)
    v = warp_nearest(valid, win, size)
    out = warp_nearest(flow, win, size).astype(np.float32, copy=False) * scale
    out[~v] = 0.0
    return out, v


def mirror_relative_pose(T: np.ndarray) -> np.ndarray:
    """Relative pose (..., 4, 4) as seen in mirrored images (see xvo.geometry.mirror_pose)."""
    from ..geometry import mirror_pose

    return mirror_pose(T)


def mirror_fisher(A: np.ndarray) -> np.ndarray:
    """Matrix-Fisher parameter (..., 3, 3) of the mirrored rotation: tr(A^T R) = tr((F A F)^T F R F)."""
    return F3 @ A @ F3
