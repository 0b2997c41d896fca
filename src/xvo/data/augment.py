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

An optional camera rotation (``rotate_prob``; sequences with intrinsics only) turns the *second*
camera about its own centre by a small yaw and pitch R_d (uniform in +-``rotate_yaw_deg`` and
+-``rotate_pitch_deg``). A pure rotation moves every pixel by the homography H = K R_d K^-1
whatever the depth, so the second frame is re-rendered exactly (up to its borders, which repeat
the edge pixels) and the labels follow: T -> T R_d (the translation is unchanged), a pseudo-label's
matrix-Fisher parameter A -> A R_d, flow f(p) -> H^-1 (p + f(p)) - p, and the second frame's mask
and depth are resampled (depth re-expressed along the new optical axis). Why: in driving video the
camera turns mostly while it moves, so a network can read speed from the size of the whole flow
field, rotation included; a slow drive through a bend, or a stop mid-turn, then reads as fast.
Rotating the second camera alone decouples the two.

An optional photometric jitter (``photo_prob``) changes the exposure of each frame of a pair
*independently*: a gain g ~ exp(U(-a, a)), a = log(1 + ``photo_gain``), and a gamma
~ exp(U(-b, b)), b = log(1 + ``photo_gamma``), as the lookup table out = 255 g (x / 255)^gamma.
No label changes: geometry is untouched. Why: a rendered or real auto-exposure changes the gain
mostly while the camera moves, so a network can learn "brighter or darker -> moving"; a network
trained without it reads 0.3 m more motion when one frame of a standing pair is 3 % brighter.

An optional still pair (``still_prob``) replaces the second frame by the first: the pair is one
frame twice and its label is no motion at all (identity pose, zero flow, the first frame's mask
and depth twice; the audio window is dropped, since a standing car's sound is unknown). Crop, flip,
camera rotation and exposure jitter still apply, so a still pair may carry a pure rotation or two
exposures. Why: a network that reads motion off the appearance of a scene (a wide open
intersection reads as fast) gives a non-zero step for a standing camera; identical frames with a
zero label pin that floor at zero. The label is exact, so it holds with or without ground truth.

An optional reversed pair (``reverse_prob``) shows the two frames in the opposite order, labelled
with the inverse motion T^-1 (a pseudo-label's (T, A) -> (T^-1, A^T): tr(A^T R) = tr((A^T)^T R^T)),
so the camera seems to drive backwards; its masks and depths swap with the frames. The renderer
writes forward flow only, so a reversed pair has no flow label, and its audio window is dropped
(a car's sound does not run backwards). Why: whatever a network reads off the *appearance* of a
scene is the same for both orders, while the label changes sign; only what differs between the
frames can explain both: a second floor, beside still pairs, for "an open road reads as fast".
Measured, it does not shorten the slow drives' steps (docs/benchmarks.md). Still pairs take
precedence.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..geometry import MIRROR


@dataclass
class AugmentConfig:
    """Augmentation settings (``crop_prob`` 0.7 and k in [0.7, 1] are the paper's)."""

    crop_prob: float = 0.7
    crop_min: float = 0.7
    crop_max: float = 1.0
    flip_prob: float = 0.0
    rotate_prob: float = 0.0
    rotate_yaw_deg: float = 1.0
    rotate_pitch_deg: float = 0.3
    photo_prob: float = 0.0
    photo_gain: float = 0.1
    photo_gamma: float = 0.1
    still_prob: float = 0.0
    reverse_prob: float = 0.0
    # False: a cropped pair teaches rotation only (its translation label is not used). A crop is
    # a longer lens: the rotation field shows the lens (its curvature across the view), the flow of
    # a translation does not (a 1.67x lens sees what a 1.67x shallower world shows), so metric
    # translation through crops is a guess at the lens, which biases every uncropped frame's speed.
    crop_translation: bool = True

    def __post_init__(self) -> None:
        if not all(0.0 <= p <= 1.0 for p in (self.crop_prob, self.flip_prob, self.rotate_prob, self.photo_prob,
                                            self.still_prob, self.reverse_prob)):
            raise ValueError("crop_prob, flip_prob, rotate_prob, photo_prob, still_prob and reverse_prob must lie "
                             "in [0, 1]")
        if not (0.0 <= self.photo_gain <= 1.0 and 0.0 <= self.photo_gamma <= 1.0):
            raise ValueError(f"photo_gain and photo_gamma must lie in [0, 1], got {self.photo_gain}, {self.photo_gamma}")
        if not (0.0 <= self.rotate_yaw_deg <= 10.0 and 0.0 <= self.rotate_pitch_deg <= 10.0):
            raise ValueError(f"rotate_yaw_deg and rotate_pitch_deg must lie in [0, 10] degrees, got "
                             f"{self.rotate_yaw_deg}, {self.rotate_pitch_deg}")
        if not 0.0 < self.crop_min <= self.crop_max <= 1.0:
            raise ValueError(f"need 0 < crop_min <= crop_max <= 1, got {self.crop_min}, {self.crop_max}")


@dataclass(frozen=True)
class Window:
    """The augmentation of one pair: a crop window as fractions of the frame (top, left, height,
    width), a flip flag, the extra (yaw, pitch) in degrees of the second camera, each frame's
    photometric (gain, gamma), whether the pair is the first frame twice (``still``) and whether its
    frames come in reverse order (``reverse``; never together with ``still``)."""

    top: float = 0.0
    left: float = 0.0
    height: float = 1.0
    width: float = 1.0
    flip: bool = False
    rotation: tuple[float, float] = (0.0, 0.0)
    photo: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 1.0), (1.0, 1.0))
    still: bool = False
    reverse: bool = False

    @property
    def rotates(self) -> bool:
        return self.rotation != (0.0, 0.0)

    @property
    def crops(self) -> bool:
        """Whether the window is a crop (a zoom: another focal length), not the whole frame."""
        return self.height < 1.0 or self.width < 1.0

    def pixels(self, H: int, W: int) -> tuple[int, int, int, int]:
        """The window in pixels of an (H, W) array: (y0, x0, h, w), at least 1 x 1, inside."""
        h = min(H, max(1, int(round(self.height * H))))
        w = min(W, max(1, int(round(self.width * W))))
        y0 = min(H - h, max(0, int(round(self.top * H))))
        x0 = min(W - w, max(0, int(round(self.left * W))))
        return y0, x0, h, w


FULL = Window()


def fit_window(win: Window, H: int, W: int, size: tuple[int, int]) -> Window:
    """``win`` taken inside the centred band of an (H, W) frame that has the aspect ratio of
    ``size`` = (h, w): how a network with ``input_fit: crop`` sees a frame of another shape (the
    pixels stay square, so a 16:9 dashcam frame keeps its field of view's geometry instead of
    being squashed; a frame of the network's own shape is unchanged).

    >>> fit_window(FULL, 90, 160, (96, 320)).height  # a 16:9 frame: its middle 0.53 in height
    0.533...
    """
    h, w = size
    band_h, band_w = min(1.0, (W * h / w) / H), min(1.0, (H * w / h) / W)
    top, left = (1.0 - band_h) / 2, (1.0 - band_w) / 2
    return dataclasses.replace(win, top=top + win.top * band_h, left=left + win.left * band_w,
                               height=win.height * band_h, width=win.width * band_w)


def sample_window(rng: np.random.Generator, cfg: AugmentConfig | None) -> Window:
    """Draw the window for one pair (always the same number of draws, for reproducibility)."""
    # the first five draws are those of the crop and flip alone, the next three the rotation's:
    # each addition keeps the earlier draws (and so earlier runs) as they were
    u = rng.random(15)
    if cfg is None:
        return FULL
    flip = bool(u[4] < cfg.flip_prob)
    still = bool(u[13] < cfg.still_prob)
    reverse = bool(u[14] < cfg.reverse_prob) and not still
    rotation = (0.0, 0.0)
    if u[5] < cfg.rotate_prob:
        rotation = (float((2 * u[6] - 1) * cfg.rotate_yaw_deg), float((2 * u[7] - 1) * cfg.rotate_pitch_deg))
    photo = FULL.photo
    if u[8] < cfg.photo_prob:
        a, b = np.log1p(cfg.photo_gain), np.log1p(cfg.photo_gamma)
        photo = tuple((float(np.exp((2 * g - 1) * a)), float(np.exp((2 * c - 1) * b)))
                      for g, c in ((u[9], u[10]), (u[11], u[12])))
    if u[0] >= cfg.crop_prob:
        return Window(flip=flip, rotation=rotation, photo=photo, still=still, reverse=reverse)
    k = cfg.crop_min + (cfg.crop_max - cfg.crop_min) * u[1]
    return Window(top=(1 - k) * u[2], left=(1 - k) * u[3], height=k, width=k, flip=flip, rotation=rotation,
                  photo=photo, still=still, reverse=reverse)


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


def window_intrinsics(K: np.ndarray, win: Window, frame: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """(3, 3) intrinsics of a frame of ``frame`` = (H, W) pixels -> those of its ``win`` resized to
    ``size`` = (h, w), as :func:`warp_image` makes it (pixel centres kept; a flip mirrors cx).

    >>> K = np.array([[100.0, 0, 159.5], [0, 100, 47.5], [0, 0, 1]])
    >>> window_intrinsics(K, FULL, (96, 320), (48, 160)).round(2).tolist()
    [[50.0, 0.0, 79.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]]
    """
    y0, x0, ch, cw = win.pixels(*frame)
    sx, sy = size[1] / cw, size[0] / ch
    out = np.array(K, np.float64)
    out[0, 0], out[0, 1], out[1, 1] = K[0, 0] * sx, K[0, 1] * sx, K[1, 1] * sy
    out[0, 2] = (K[0, 2] - x0 + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] - y0 + 0.5) * sy - 0.5
    if win.flip:
        out[0, 2] = size[1] - 1 - out[0, 2]
    return out


def photometric(img: np.ndarray, gain: float, gamma: float) -> np.ndarray:
    """A uint8 image with its exposure changed: 255 gain (x / 255)^gamma, clipped (one lookup).

    >>> photometric(np.array([[0, 64, 255]], np.uint8), 1.1, 1.0).tolist()
    [[0, 70, 255]]
    """
    if (gain, gamma) == (1.0, 1.0):
        return img
    import cv2

    lut = np.clip(np.rint(255.0 * gain * (np.arange(256) / 255.0) ** gamma), 0, 255).astype(np.uint8)
    return cv2.LUT(img, lut).reshape(img.shape)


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


def compose_flow(first: np.ndarray, first_valid: np.ndarray, second: np.ndarray,
                 second_valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward flows i -> j and j -> k (H, W, 2) pixels with valid maps (H, W) -> the flow i -> k.

    Each pixel follows ``first`` to p + first(p), then ``second`` read there bilinearly, so
    moving objects compose as the static scene does. The result is valid where both are (the
    second at the nearest pixel) and the midway point lies inside the frame; elsewhere it is 0.

    >>> f = np.full((4, 6, 2), [1.0, 0.0], np.float32); ok = np.ones((4, 6), bool)
    >>> out, v = compose_flow(f, ok, f, ok)
    >>> float(out[0, 0, 0]), bool(v[:, :5].all()), bool(v[:, 5].any())  # the last column leaves the frame
    (2.0, True, False)
    """
    import cv2

    H, W = first.shape[:2]
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    mx, my = xs + first[..., 0], ys + first[..., 1]
    inside = (mx >= 0) & (mx <= W - 1) & (my >= 0) & (my <= H - 1)
    step = np.stack([cv2.remap(np.ascontiguousarray(second[..., c]), mx, my, cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE) for c in range(2)], -1)
    later = second_valid[np.clip(np.rint(my), 0, H - 1).astype(int), np.clip(np.rint(mx), 0, W - 1).astype(int)]
    valid = first_valid & inside & later
    out = (first + step).astype(np.float32)
    out[~valid] = 0.0
    return out, valid


class CameraRotation:
    """The second camera turned about its centre by ``rotation`` = (yaw, pitch) degrees, for an
    image of intrinsics ``K`` (3, 3): re-renders its image, mask and depth and maps the labels.

    >>> rot = CameraRotation(np.array([[100.0, 0, 80], [0, 100, 45], [0, 0, 1]]), (1.0, 0.0))
    >>> bool(np.allclose(rot.pose(np.eye(4))[:3, 3], 0.0))  # the translation is unchanged
    True
    """

    def __init__(self, K: np.ndarray, rotation: tuple[float, float]):
        from ..geometry import euler_to_rotation

        self.K = np.asarray(K, np.float64)
        yaw, pitch = rotation
        self.R = euler_to_rotation(np.array([pitch, yaw, 0.0]), degrees=True)  # new camera in the old one
        self.H = self.K @ self.R @ np.linalg.inv(self.K)  # new pixel -> old pixel
        self.H_inv = np.linalg.inv(self.H)

    def pose(self, T: np.ndarray) -> np.ndarray:
        """Relative pose (4, 4) from the first camera to the turned second camera: T diag(R_d, 1)."""
        out = np.array(T, np.float64)
        out[:3, :3] = out[:3, :3] @ self.R
        return out

    def fisher(self, A: np.ndarray) -> np.ndarray:
        """Matrix-Fisher parameter (3, 3) of R R_d when A is that of R: tr(A^T R) = tr((A R_d)^T R R_d)."""
        return np.asarray(A, np.float64) @ self.R

    def _warp(self, arr: np.ndarray, interp: int, border: int, value: float = 0.0) -> np.ndarray:
        import cv2

        h, w = arr.shape[:2]
        out = cv2.warpPerspective(arr, self.H, (w, h), flags=interp | cv2.WARP_INVERSE_MAP, borderMode=border,
                                  borderValue=value)
        return out.reshape(arr.shape)

    def image(self, img: np.ndarray) -> np.ndarray:
        """(H, W, C) image of the second camera as the turned camera sees it (edges repeated)."""
        import cv2

        return self._warp(img, cv2.INTER_LINEAR, cv2.BORDER_REPLICATE)

    def mask(self, mask: np.ndarray) -> np.ndarray:
        """(H, W) class ids of the second frame, nearest; outside the old view: 255 (unknown)."""
        import cv2

        return self._warp(mask, cv2.INTER_NEAREST, cv2.BORDER_CONSTANT, 255)

    def depth(self, depth: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) depth (m, along the optical axis) and validity of the second frame after the turn."""
        import cv2

        d = self._warp(depth.astype(np.float32), cv2.INTER_NEAREST, cv2.BORDER_CONSTANT, 0)
        v = self._warp(valid.astype(np.uint8), cv2.INTER_NEAREST, cv2.BORDER_CONSTANT, 0) > 0
        # new pixel p' sees the old point z K^-1 p_old with p_old = H p' / w, w = (H p')_z; in the
        # new camera it lies at (z / w) K^-1 p', so its new depth is z / w
        w = _homogeneous_pixels(*depth.shape) @ self.H[2]
        return (d / w).astype(np.float32), v

    def flow(self, flow: np.ndarray) -> np.ndarray:
        """Forward flow (H, W, 2) from the first frame to the turned second one: H^-1 (p + f) - p."""
        p = _homogeneous_pixels(*flow.shape[:2])
        target = p.copy()
        target[..., :2] += flow
        q = target @ self.H_inv.T
        return (q[..., :2] / q[..., 2:] - p[..., :2]).astype(np.float32)


def _homogeneous_pixels(h: int, w: int) -> np.ndarray:
    """(h, w, 3) float64 pixel coordinates (x, y, 1)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([xx, yy, np.ones_like(xx)], -1)


def mirror_relative_pose(T: np.ndarray) -> np.ndarray:
    """Relative pose (..., 4, 4) as seen in mirrored images (see xvo.geometry.mirror_pose)."""
    from ..geometry import mirror_pose

    return mirror_pose(T)


def mirror_fisher(A: np.ndarray) -> np.ndarray:
    """Matrix-Fisher parameter (..., 3, 3) of the mirrored rotation: tr(A^T R) = tr((F A F)^T F R F)."""
    return MIRROR @ A @ MIRROR
