"""Auxiliary decoders on the (B, N, D) token grid: segmentation, flow, depth, audio.

Dense decoders (seg, flow, depth) share one FCN design: tokens reshaped to D x gh x gw, a
chain of transposed convolutions (stride > 1 where the output size needs it, "same" size
otherwise), then a 3x3 conv. Output conventions (at ``out_size``, H/4 x W/4 by default):

- seg: (B, 2, h, w) probabilities of a dynamic object (sigmoid), one map per input frame.
- flow: (B, 2, h, w) forward flow (u, v) frame 1 -> frame 2 in pixels of the OUTPUT grid.
- depth: (B, 2, h, w) natural log of depth in metres, one map per frame (no activation:
  the log keeps near and far errors comparable and any real number is a valid depth).

Audio: a lean adapter (1x1 conv on the N-token sequence), a 1-D U-Net (residual conv blocks,
self-attention at the bottom, skips), x2 up-sampling stages to >= L samples, a conv to 2
channels, a linear resize to exactly L. Deterministic: no diffusion time, no noise.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import AudioDecoderConfig, DenseDecoderConfig
from .encoder import init_msra


def _prime_factors(n: int) -> list[int]:
    out, p = [], 2
    while n > 1:
        while n % p == 0:
            out.append(p)
            n //= p
        p += 1
    return sorted(out, reverse=True)


def upsampling_schedule(grid: tuple[int, int], out: tuple[int, int], layers: int) -> list[tuple[int, int]]:
    """Per-layer (row, col) strides of the transposed convs taking ``grid`` to ``out``.

    >>> upsampling_schedule((8, 10), (96, 160), 11)[:6]
    [(3, 2), (1, 1), (2, 2), (1, 1), (1, 1), (2, 2)]
    """
    fh, fw = _prime_factors(out[0] // grid[0]), _prime_factors(out[1] // grid[1])
    k = max(len(fh), len(fw))
    if k > layers:
        raise ValueError(f"{layers} layers cannot up-sample {grid} to {out} (needs {k} stride-2+ layers)")
    fh, fw = fh + [1] * (k - len(fh)), fw + [1] * (k - len(fw))
    strides = [(1, 1)] * layers
    for i in range(k):  # spread the up-sampling layers evenly over the chain
        strides[i * layers // k] = (fh[i], fw[i])
    return strides


class DenseDecoder(nn.Module):
    """(B, N, D) tokens on a gh x gw grid -> (B, out_channels, *out_size)."""

    def __init__(self, cfg: DenseDecoderConfig, width: int, grid: tuple[int, int], out_size: tuple[int, int],
                 out_channels: int, sigmoid: bool):
        super().__init__()
        self.grid, self.out_size, self.sigmoid = grid, tuple(out_size), sigmoid
        layers, c = [], width
        for ch, (sh, sw) in zip(cfg.channels, upsampling_schedule(grid, out_size, len(cfg.channels)), strict=True):
            # kernel s + 2, padding 1: exactly s-fold up-sampling (s = 1 keeps the size).
            layers += [nn.ConvTranspose2d(c, ch, (sh + 2, sw + 2), (sh, sw), padding=1), nn.LeakyReLU(0.1)]
            c = ch
        layers.append(nn.Conv2d(c, out_channels, 3, padding=1))
        self.net = nn.Sequential(*layers)
        init_msra(self.net)
        layers[-1].weight.data.mul_(0.1)  # start near 0 (0.5 after the sigmoid)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        b, n, d = tokens.shape
        x = self.net(tokens.transpose(1, 2).reshape(b, d, *self.grid))
        return torch.sigmoid(x) if self.sigmoid else x


def _groups(ch: int) -> int:
    return 8 if ch % 8 == 0 else (4 if ch % 4 == 0 else 1)


class ResBlock1d(nn.Module):
    """GroupNorm -> SiLU -> conv3, twice, plus a (1x1 if needed) skip."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.GroupNorm(_groups(cin), cin), nn.SiLU(), nn.Conv1d(cin, cout, 3, padding=1),
            nn.GroupNorm(_groups(cout), cout), nn.SiLU(), nn.Conv1d(cout, cout, 3, padding=1),
        )
        self.skip = nn.Identity() if cin == cout else nn.Conv1d(cin, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.skip(x) + self.net(x)


class Attention1d(nn.Module):
    """Residual multi-head self-attention over the time axis of (B, C, T)."""

    def __init__(self, ch: int, heads: int):
        super().__init__()
        if ch % heads:
            raise ValueError(f"audio attention: {ch} channels not divisible by {heads} heads")
        self.heads = heads
        self.norm = nn.GroupNorm(_groups(ch), ch)
        self.qkv = nn.Conv1d(ch, 3 * ch, 1)
        self.proj = nn.Conv1d(ch, ch, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, t = x.shape
        q, k, v = self.qkv(self.norm(x)).view(b, 3, self.heads, c // self.heads, t).transpose(-1, -2).unbind(1)
        y = F.scaled_dot_product_attention(q, k, v)  # (B, heads, T, c/heads)
        return x + self.proj(y.transpose(-1, -2).reshape(b, c, t))


class AudioDecoder(nn.Module):
    """(B, N, D) tokens -> (B, 2, L) stereo waveform of the pair window."""

    def __init__(self, cfg: AudioDecoderConfig, width: int, n_tokens: int):
        super().__init__()
        self.length = cfg.length
        u0, u1, u2 = cfg.unet
        self.adapter = nn.Conv1d(width, cfg.adapter, 1)
        self.down0 = ResBlock1d(cfg.adapter, u0)
        self.down1 = ResBlock1d(u0, u1)
        self.mid = nn.Sequential(ResBlock1d(u1, u2), Attention1d(u2, cfg.heads), ResBlock1d(u2, u2))
        self.up1 = ResBlock1d(u2 + u1, u1)
        self.up0 = ResBlock1d(u1 + u0, u0)
        ups, c = [], u0
        for ch in cfg.up:
            ups.append(nn.ModuleDict({"conv": nn.Conv1d(c, c, 3, padding=1), "res": ResBlock1d(c, ch)}))
            c = ch
        self.ups = nn.ModuleList(ups)
        self.out = nn.Sequential(nn.GroupNorm(_groups(c), c), nn.SiLU(), nn.Conv1d(c, 2, 3, padding=1))

    @staticmethod
    def _pool(x: torch.Tensor) -> torch.Tensor:
        return F.avg_pool1d(x, 2, ceil_mode=True)

    @staticmethod
    def _up_to(x: torch.Tensor, length: int) -> torch.Tensor:
        return F.interpolate(x, size=length, mode="nearest")

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        x = self.adapter(tokens.transpose(1, 2))  # (B, adapter, N)
        s0 = self.down0(x)
        s1 = self.down1(self._pool(s0))
        x = self.mid(self._pool(s1))
        x = self.up1(torch.cat((self._up_to(x, s1.shape[-1]), s1), 1))
        x = self.up0(torch.cat((self._up_to(x, s0.shape[-1]), s0), 1))
        for stage in self.ups:
            x = stage["res"](stage["conv"](self._up_to(x, 2 * x.shape[-1])))
        x = self.out(x)
        if x.shape[-1] != self.length:
            x = F.interpolate(x, size=self.length, mode="linear", align_corners=False)
        return x


__all__ = ["AudioDecoder", "DenseDecoder", "upsampling_schedule"]
