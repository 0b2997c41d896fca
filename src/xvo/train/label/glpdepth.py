"""GLPDepth (Kim et al., 2022), the depth labeller of the XVO paper, in plain PyTorch.

The network of GLPDepth's NYU Depth v2 checkpoint (``best_model_nyu.ckpt``), parameter name for
parameter name, so that file loads as it is:

- encoder: the Mix Transformer MiT-b4 of SegFormer: four stages of overlapping patch
  embeddings (7x7 stride 4, then 3x3 stride 2; LayerNorm), transformer blocks with
  spatial-reduction attention (keys and values from a ``sr``-strided convolution, reductions
  8, 4, 2, 1) and a Mix-FFN (linear, 3x3 depth-wise convolution, GELU, linear); widths
  64, 128, 320, 512, heads 1, 2, 5, 8, depths 3, 8, 27, 3; feature maps at 1/4 ... 1/32;
- decoder: 1x1 convolutions of the 1/32, 1/16 and 1/8 maps to 64 channels, bilinear x2
  up-sampling and three selective feature fusions (a two-channel sigmoid attention that mixes
  the local and the global map), then x4 up to the input size;
- depth = 10 m x sigmoid(two 3x3 convolutions) (NYU's range: 0 to 10 m).

Input: RGB in [0, 1] (no mean / std normalisation), sides multiples of 32. The labeller resizes
each frame to ``work_size`` and the depth back. GLPDepth NYU is an indoor model: its metres on
driving video are a relative depth on an indoor scale, which is what the paper's students learn
from (the depth decoder is an auxiliary task; the pose scale comes from the pose labels).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ...errors import MissingFileError
from .base import DepthLabeller
from .weights import load_into

MAX_DEPTH = 10.0
"""GLPDepth NYU's output range in metres: 10 x sigmoid."""

MIT_B4 = {"widths": (64, 128, 320, 512), "heads": (1, 2, 5, 8), "depths": (3, 8, 27, 3), "reductions": (8, 4, 2, 1)}


class PatchEmbed(nn.Module):
    """Overlapping patch embedding: (B, C, H, W) -> tokens (B, N, D), grid (h, w)."""

    def __init__(self, cin: int, dim: int, kernel: int, stride: int):
        super().__init__()
        self.proj = nn.Conv2d(cin, dim, kernel, stride, kernel // 2)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, int, int]:
        x = self.proj(x)
        h, w = x.shape[-2:]
        return self.norm(x.flatten(2).transpose(1, 2)), h, w


class ReducedAttention(nn.Module):
    """Multi-head attention whose keys and values come from a ``reduction``-strided grid."""

    def __init__(self, dim: int, heads: int, reduction: int):
        super().__init__()
        self.heads, self.reduction = heads, reduction
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        if reduction > 1:
            self.sr = nn.Conv2d(dim, dim, reduction, reduction)
            self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        B, N, D = x.shape
        q = self.q(x).view(B, N, self.heads, D // self.heads).transpose(1, 2)
        src = x
        if self.reduction > 1:
            src = self.sr(x.transpose(1, 2).reshape(B, D, h, w)).flatten(2).transpose(1, 2)
            src = self.norm(src)
        k, v = self.kv(src).view(B, -1, 2, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(B, N, D))


class DWConv(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, 3, 1, 1, groups=dim)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        B, N, C = x.shape
        return self.dwconv(x.transpose(1, 2).reshape(B, C, h, w)).flatten(2).transpose(1, 2)


class MixFFN(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.dwconv = DWConv(hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        return self.fc2(F.gelu(self.dwconv(self.fc1(x), h, w)))


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, reduction: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = ReducedAttention(dim, heads, reduction)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = MixFFN(dim, 4 * dim)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), h, w)
        return x + self.mlp(self.norm2(x), h, w)


class MixTransformer(nn.Module):
    """SegFormer's encoder: (B, 3, H, W) -> four maps (B, C_k, H / 2^(k+2), W / 2^(k+2))."""

    def __init__(self, widths=MIT_B4["widths"], heads=MIT_B4["heads"], depths=MIT_B4["depths"],
                 reductions=MIT_B4["reductions"]):
        super().__init__()
        cin = 3
        for k in range(4):
            kernel, stride = (7, 4) if k == 0 else (3, 2)
            setattr(self, f"patch_embed{k + 1}", PatchEmbed(cin, widths[k], kernel, stride))
            setattr(self, f"block{k + 1}", nn.ModuleList(Block(widths[k], heads[k], reductions[k]) for _ in range(depths[k])))
            setattr(self, f"norm{k + 1}", nn.LayerNorm(widths[k], eps=1e-6))
            cin = widths[k]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        maps = []
        for k in range(1, 5):
            t, h, w = getattr(self, f"patch_embed{k}")(x)
            for blk in getattr(self, f"block{k}"):
                t = blk(t, h, w)
            t = getattr(self, f"norm{k}")(t)
            x = t.transpose(1, 2).reshape(t.shape[0], -1, h, w)
            maps.append(x)
        return maps


def _conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1), nn.BatchNorm2d(cout), nn.ReLU())


class SelectiveFusion(nn.Module):
    """Mix a local and a global map (B, C, h, w) by a two-channel sigmoid attention."""

    def __init__(self, c: int = 64):
        super().__init__()
        self.conv1 = _conv_bn_relu(2 * c, c)
        self.conv2 = _conv_bn_relu(c, c // 2)
        self.conv3 = nn.Conv2d(c // 2, 2, 3, 1, 1)

    def forward(self, local: torch.Tensor, glob: torch.Tensor) -> torch.Tensor:
        a = torch.sigmoid(self.conv3(self.conv2(self.conv1(torch.cat((local, glob), 1)))))
        return local * a[:, :1] + glob * a[:, 1:]


class Decoder(nn.Module):
    def __init__(self, widths=(512, 320, 128), c: int = 64):
        super().__init__()
        self.bot_conv = nn.Conv2d(widths[0], c, 1)
        self.skip_conv1 = nn.Conv2d(widths[1], c, 1)
        self.skip_conv2 = nn.Conv2d(widths[2], c, 1)
        self.fusion1, self.fusion2, self.fusion3 = SelectiveFusion(c), SelectiveFusion(c), SelectiveFusion(c)

    @staticmethod
    def _up(x: torch.Tensor, f: int = 2) -> torch.Tensor:
        return F.interpolate(x, scale_factor=f, mode="bilinear", align_corners=False)

    def forward(self, x1: torch.Tensor, x2: torch.Tensor, x3: torch.Tensor, x4: torch.Tensor) -> torch.Tensor:
        out = self.fusion1(self.skip_conv1(x3), self._up(self.bot_conv(x4)))
        out = self.fusion2(self.skip_conv2(x2), self._up(out))
        out = self.fusion3(x1, self._up(out))
        return self._up(self._up(out))  # two x2 steps, as the checkpoint was trained


class GLPDepth(nn.Module):
    """(B, 3, H, W) RGB in [0, 1], H and W multiples of 32 -> depth (B, 1, H, W) in metres."""

    def __init__(self, max_depth: float = MAX_DEPTH):
        super().__init__()
        self.max_depth = float(max_depth)
        self.encoder = MixTransformer()
        self.decoder = Decoder()
        self.last_layer_depth = nn.Sequential(nn.Conv2d(64, 64, 3, 1, 1), nn.ReLU(), nn.Conv2d(64, 1, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.last_layer_depth(self.decoder(*self.encoder(x)))) * self.max_depth


@dataclass
class GLPDepthLabeller(DepthLabeller):
    """GLPDepth NYU on frames resized to ``work_size`` (multiples of 32); depth resized back."""

    name: str = "glpdepth"
    model: Any = None
    device: Any = "cpu"
    work_size: tuple[int, int] = (352, 640)

    @classmethod
    def load(cls, weights: str | Path | None, device: Any = "cpu") -> GLPDepthLabeller:
        if weights is None:
            raise MissingFileError("the glpdepth labeller needs its weights: pass --depth-weights FILE "
                                   "(GLPDepth's NYU checkpoint best_model_nyu.ckpt, from the GLPDepth repository's "
                                   "release, or a .safetensors of it)")
        path = Path(weights)
        if not path.is_file():
            raise MissingFileError(f"{path}: GLPDepth weights file not found")
        net = GLPDepth()
        load_into(net, path, "GLPDepth (MiT-b4, NYU)")
        return cls(weights=path, model=net.to(device).eval(), device=device)

    def record(self) -> dict[str, Any]:
        return {**super().record(), "work_size": list(self.work_size), "max_depth_m": MAX_DEPTH}

    def depth(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        B, H, W = frames.shape[:3]
        h, w = self.work_size
        x = torch.from_numpy(np.ascontiguousarray(frames)).to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
        with torch.inference_mode():
            d = self.model(F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True))
            d = F.interpolate(d, size=(H, W), mode="bilinear", align_corners=False)[:, 0]
        out = d.float().cpu().numpy()
        return out, np.isfinite(out) & (out > 0)
