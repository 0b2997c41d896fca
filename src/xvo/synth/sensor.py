"""The camera between scene radiance and pixels: exposure, optics, noise, tone curve.

:class:`Sensor` turns the renderer's linear radiance (H, W, 3) into an sRGB uint8 image. With
``effects=False`` only the fixed tone curve is applied, which keeps brightness constancy
between frames exact (what the photometric tests need). With effects on, per sequence:
auto-exposure (smoothed over frames), vignetting, lens blur, motion blur along the flow,
Poisson-Gaussian noise (stronger at night), lens dirt, and raindrops on the lens in rain.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F


def tone(linear: torch.Tensor) -> torch.Tensor:
    """Filmic-ish tone curve and sRGB gamma: linear radiance >= 0 -> [0, 1]."""
    return _tone_(linear.clamp(min=0))


def _tone_(x: torch.Tensor) -> torch.Tensor:
    """:func:`tone` in place on ``x`` (already >= 0). In-place steps keep the image in the cache,
    which matters more on the CPU than the arithmetic."""
    x = x.mul_(-1.4).exp_().neg_().add_(1.0).clamp_(0, 1)
    # x ** (1 / 2.2) as exp(log(x) / 2.2) (log 0 = -inf -> 0): several times faster on the
    # CPU than a fractional pow, equal to within float rounding.
    return x.log_().mul_(1 / 2.2).exp_()


def to_uint8(img01: torch.Tensor) -> np.ndarray:
    return _to_uint8_(img01 * 255.0)


def _to_uint8_(x255: torch.Tensor) -> np.ndarray:
    """:func:`to_uint8` of an image already scaled by 255, in place."""
    return x255.add_(0.5).clamp_(0, 255).to(torch.uint8).cpu().numpy()


def _gauss_kernel(sigma: float, device) -> torch.Tensor:
    r = max(1, int(math.ceil(2.5 * sigma)))
    x = torch.arange(-r, r + 1, dtype=torch.float32, device=device)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def blur(img: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of (H, W, C) (edges replicated): sums of shifted slices, which
    beat conv2d for these few-tap kernels on the CPU."""
    if sigma < 0.2:
        return img
    k = _gauss_kernel(sigma, img.device)
    if img.device.type == "cpu" and img.dtype == torch.float32 and img.shape[-1] <= 4:
        import cv2  # the same separable filter, vectorised, several times faster

        kn = k.numpy()
        out = cv2.sepFilter2D(np.ascontiguousarray(img.numpy()), -1, kn, kn, borderType=cv2.BORDER_REPLICATE)
        return torch.from_numpy(out.reshape(img.shape))
    r = len(k) // 2
    h, w = img.shape[:2]
    x = F.pad(img.permute(2, 0, 1)[None], (r, r, 0, 0), mode="replicate")[0]
    out = sum(k[j] * x[:, :, j:j + w] for j in range(len(k)))
    x = F.pad(out[None], (0, 0, r, r), mode="replicate")[0]
    out = sum(k[j] * x[:, j:j + h, :] for j in range(len(k)))
    return out.permute(1, 2, 0)


class Sensor:
    """Per-sequence camera effects; deterministic for a seed."""

    def __init__(self, height: int, width: int, seed: int, *, effects: bool = True, night: bool = False,
                 rain: bool = False, device: str | torch.device = "cpu"):
        self.h, self.w = height, width
        self.effects = effects
        self.night = night
        self.dev = torch.device(device)
        rng = np.random.default_rng(seed)
        self.seed = seed
        scale = width / 1000.0
        self.vignette = rng.uniform(0.15, 0.45)
        self.lens_sigma = rng.uniform(0.3, 0.9) * max(scale * 2.5, 0.4)
        self.shutter = (rng.uniform(0.15, 0.4) if night else rng.uniform(0.0, 0.08))
        self.read_noise = rng.uniform(0.002, 0.006) * (3.0 if night else 1.0)
        self.shot_noise = rng.uniform(0.004, 0.012) * (2.0 if night else 1.0)
        self.gain = None
        yy, xx = torch.meshgrid(torch.linspace(-1, 1, height, device=self.dev),
                                torch.linspace(-1, 1, width, device=self.dev), indexing="ij")
        r2 = (xx**2 * (width / max(width, height)) ** 2 + yy**2 * (height / max(width, height)) ** 2)
        self.vig = (1 - self.vignette * r2.clamp(max=2) / 2)[..., None]
        # Lens dirt: a few soft dark blobs; raindrops: bright-edged discs showing a blurred scene.
        dirt = torch.zeros(height, width, device=self.dev)
        if rng.random() < 0.3:
            for _ in range(int(rng.integers(2, 6))):
                cx, cy, rad = rng.uniform(0, width), rng.uniform(0, height), rng.uniform(0.05, 0.2) * width
                d2 = ((torch.arange(width, device=self.dev)[None] - cx) ** 2
                      + (torch.arange(height, device=self.dev)[:, None] - cy) ** 2) / rad**2
                dirt += rng.uniform(0.05, 0.2) * torch.exp(-d2)
        self.dirt = (1 - dirt.clamp(max=0.5))[..., None]
        self.vig_dirt = self.vig * self.dirt
        drops = torch.zeros(height, width, device=self.dev)
        if rain:
            for _ in range(int(rng.integers(8, 25))):
                cx, cy = rng.uniform(0, width), rng.uniform(0, height)
                rad = rng.uniform(0.008, 0.03) * width + 1.0
                d = torch.sqrt((torch.arange(width, device=self.dev)[None] - cx) ** 2
                               + ((torch.arange(height, device=self.dev)[:, None] - cy) * 1.2) ** 2)
                drops = torch.maximum(drops, ((rad - d) / 1.5).clamp(0, 1))
        self.drops = drops[..., None]
        self.has_drops = rain

    def __call__(self, linear: torch.Tensor, index: int, flow: torch.Tensor | None = None) -> np.ndarray:
        """Linear radiance (H, W, 3) of frame ``index`` -> sRGB uint8 (H, W, 3)."""
        if not self.effects:
            return to_uint8(tone(linear))
        img = linear
        # Motion blur: average along the flow over the shutter time.
        if flow is not None and self.shutter > 0.01 and float(flow.abs().max()) * self.shutter > 0.25:
            img = self._motion_blur(img, flow)
        img = blur(img, self.lens_sigma)
        # Auto-exposure towards a mid-grey mean luminance, smoothed over frames.
        lum = float((img.reshape(-1, 3) @ self._lum_w(img.device)).mean())
        target = 0.18 if not self.night else 0.09
        want = float(np.clip(target / max(lum, 1e-4), 0.25, 4.0))
        self.gain = want if self.gain is None else self.gain * 0.8 + want * 0.2
        img = img * (self.gain * self.vig_dirt)  # a fresh tensor: the steps below work in place
        if self.has_drops:
            soft = blur(img, 3.0 + 0.01 * self.w)
            img = img * (1 - self.drops) + (soft * 1.15 + 0.02) * self.drops
        out = _tone_(img.clamp_(min=0))
        g = torch.Generator(device="cpu").manual_seed(self.seed * 100003 + index)
        n1 = torch.randn(out.shape, generator=g).to(out.device)
        # sigma = sqrt(read^2 + shot^2 * out); out + sigma * n1, clamped to [0, 1].
        sigma = torch.mul(out, self.shot_noise**2).add_(self.read_noise**2).sqrt_()
        out = out.addcmul_(sigma, n1).clamp_(0, 1)
        return _to_uint8_(out.mul_(255.0))

    def _lum_w(self, device) -> torch.Tensor:
        return torch.tensor([0.2126, 0.7152, 0.0722], device=device)

    def _motion_blur(self, img: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
        h, w = self.h, self.w
        if getattr(self, "_grid", None) is None:
            ys, xs = torch.meshgrid(torch.arange(h, device=img.device, dtype=torch.float32),
                                    torch.arange(w, device=img.device, dtype=torch.float32), indexing="ij")
            # Pixel centres in grid_sample's normalised coordinates, and pixels -> normalised.
            self._grid = torch.stack([xs / (w - 1) * 2 - 1, ys / (h - 1) * 2 - 1], -1)  # (H, W, 2)
            self._to_norm = torch.tensor([2.0 / (w - 1), 2.0 / (h - 1)], device=img.device)
        taps = (-0.35, 0.35)  # two samples along the motion over the shutter time
        step = flow * (self.shutter * self._to_norm)  # (H, W, 2) normalised
        g = torch.stack([torch.add(self._grid, step, alpha=a) for a in taps])  # (taps, H, W, 2)
        src = img.permute(2, 0, 1)[None].expand(len(taps), -1, -1, -1)
        out = F.grid_sample(src, g, mode="bilinear", padding_mode="border", align_corners=True)
        return (out.sum(0) / len(taps)).permute(1, 2, 0)
