"""Token encoders on the flow-encoder map, (B, C, h, w) -> (B, N, D) tokens on the token grid.

- :class:`TokenEncoder` (``kind: vit``, the paper): patch embedding, learned positions,
  pre-norm self-attention blocks, final LayerNorm, no class token.
- :class:`ConvTokenEncoder` (``kind: conv``): 3x3 conv + BatchNorm + ReLU blocks (stride-2
  stages while the patch halves evenly), then average pooling of what is left of the patch.
  BatchNorm removes what all pairs share and keeps what differs: it learns pose on a CPU
  budget where the ViT path, from the same flow-pretrained encoder, stays at the mean step.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import TransformerConfig


class Attention(nn.Module):
    def __init__(self, width: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.dropout = dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, D) -> (B, N, D)."""
        b, n, d = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.proj(y.transpose(1, 2).reshape(b, n, d))


class Block(nn.Module):
    """Pre-norm transformer block: x + Attn(LN(x)), then x + MLP(LN(x)) with GELU."""

    def __init__(self, width: int, heads: int, mlp: int, dropout: float = 0.0, eps: float = 1e-5):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, eps=eps)
        self.attn = Attention(width, heads, dropout)
        self.norm2 = nn.LayerNorm(width, eps=eps)
        self.mlp = nn.Sequential(nn.Linear(width, mlp), nn.GELU(), nn.Dropout(dropout), nn.Linear(mlp, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


Maps = torch.Tensor | tuple[torch.Tensor, ...]
"""A (B, C, h, w) map, or maps (B, C_i, h, w) that stand for their concatenation on channels."""


def conv_on_parts(conv: nn.Conv2d, maps: Maps) -> torch.Tensor:
    """``conv(torch.cat(maps, 1))`` without the concatenation: the sum of each part's convolution
    with its slice of the weight. The same function and parameters; but a part that needs no
    gradient (a frozen encoder's map) gets no input gradient, which for the ``small`` token
    encoder's first convolution (282 of its 346 input channels frozen) is most of its backward.

    >>> conv = nn.Conv2d(5, 4, 3, padding=1)
    >>> a, b = torch.randn(2, 3, 6, 8), torch.randn(2, 2, 6, 8)
    >>> torch.allclose(conv_on_parts(conv, (a, b)), conv(torch.cat((a, b), 1)), atol=1e-5)
    True
    """
    if isinstance(maps, torch.Tensor):
        return conv(maps)
    if len(maps) == 1:
        return conv(maps[0])
    out, c = None, 0
    for k, part in enumerate(maps):
        w = conv.weight[:, c : c + part.shape[1]]
        y = F.conv2d(part, w, conv.bias if k == 0 else None, conv.stride, conv.padding, conv.dilation, conv.groups)
        out, c = y if out is None else out + y, c + part.shape[1]
    if c != conv.in_channels:
        raise ValueError(f"conv_on_parts: the parts have {c} channels, the convolution takes {conv.in_channels}")
    return out


class TokenEncoder(nn.Module):
    """(B, C, h, w) encoder map -> (B, N, D) tokens, N = (h / ph) * (w / pw) in row-major order."""

    def __init__(self, cfg: TransformerConfig, in_channels: int, grid: tuple[int, int]):
        super().__init__()
        self.grid = grid
        self.embed = nn.Conv2d(in_channels, cfg.width, kernel_size=cfg.patch, stride=cfg.patch)
        self.pos = nn.Parameter(torch.zeros(1, grid[0] * grid[1], cfg.width))
        nn.init.trunc_normal_(self.pos, std=0.02)
        self.blocks = nn.Sequential(*[Block(cfg.width, cfg.heads, cfg.mlp, cfg.dropout, cfg.norm_eps)
                                      for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(cfg.width, eps=cfg.norm_eps)

    def forward(self, maps: Maps) -> torch.Tensor:
        x = maps if isinstance(maps, torch.Tensor) else torch.cat(maps, 1)
        x = self.embed(x).flatten(2).transpose(1, 2) + self.pos
        return self.norm(self.blocks(x))


class ConvTokenEncoder(nn.Module):
    """(B, C, h, w) encoder map -> (B, N, D) tokens, N = grid rows x cols in row-major order.

    While both patch sides are even, a stride-2 stage (two 3x3 conv + BatchNorm + ReLU blocks,
    the first with stride 2) halves the map; what is left of the patch is average-pooled (exact,
    and exportable to ONNX). A patch with an odd side gets ``depth`` stride-1 blocks instead.
    Stride-2 stages widen the receptive field to the whole image (a global motion pattern: the
    focus of expansion, a rotation) at a fraction of the stride-1 cost. The first convolution reads the
    encoder map and the early-fusion map as parts (:func:`conv_on_parts`)."""

    def __init__(self, cfg: TransformerConfig, in_channels: int, grid: tuple[int, int]):
        super().__init__()
        self.grid = grid
        (ph, pw), downs = cfg.patch, 0
        while ph % 2 == 0 and pw % 2 == 0:
            ph, pw, downs = ph // 2, pw // 2, downs + 1
        layers, c = [], in_channels
        if downs:
            for k in range(downs):
                ch = max(8, cfg.width >> (downs - 1 - k))
                layers += _conv_bn_relu(c, ch, 2) + _conv_bn_relu(ch, ch, 1)
                c = ch
        else:
            for k in range(max(2, cfg.depth)):
                ch = cfg.width // 2 if k == 0 else cfg.width
                layers += _conv_bn_relu(c, ch, 1)
                c = ch
        if (ph, pw) != (1, 1):
            layers.append(nn.AvgPool2d((ph, pw)))
        self.body = nn.Sequential(*layers)
        for m in self.body.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")

    def forward(self, maps: Maps) -> torch.Tensor:
        x = conv_on_parts(self.body[0], maps)
        return self.body[1:](x).flatten(2).transpose(1, 2)


def _conv_bn_relu(cin: int, cout: int, stride: int) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


__all__ = ["Attention", "Block", "ConvTokenEncoder", "Maps", "TokenEncoder", "conv_on_parts"]
