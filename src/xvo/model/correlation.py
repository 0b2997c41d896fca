"""Local correlation (cost volume) and bilinear warping, pure PyTorch (CPU, GPU, ONNX).

The correlation runs as small matrix products: each row of ``f1`` is cut into tiles of
:data:`TILE` pixels, and a tile's products with the ``TILE + 2 md`` pixels of a row of ``f2``
around it hold every horizontal shift of that tile on one band of the product. The products go
to the BLAS / oneDNN kernels, which accumulate in float32 under bf16 autocast too: 1.7-3.4x
faster than a multiply-and-sum per shift on the CPU (``benchmarks/correlation.py``), for
``(2 md + TILE) / (2 md + 1)`` times the multiplications. ONNX tracing takes the
multiply-and-sum loop (``as_strided`` views do not export); the two agree to float rounding
(tested).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def correlation(f1: torch.Tensor, f2: torch.Tensor, max_disp: int) -> torch.Tensor:
    """Cost volume between ``f1`` and ``f2`` for every shift in [-md, md]^2.

    ``out[:, k, y, x] = mean_c f1[:, c, y, x] * f2[:, c, y + dy, x + dx]`` with
    ``k = (dy + md) * (2 md + 1) + (dx + md)``; positions shifted outside ``f2`` read zeros.

    Args:
        f1, f2: (B, C, H, W) features.
        max_disp: md >= 0.
    Returns:
        (B, (2 md + 1)^2, H, W), normalised by the channel count C.

    When gradients are needed a custom backward accumulates in place into one padded
    buffer (autograd's slicing backward would allocate a full zero tensor per shift: ~3x
    slower); without gradients (inference, ONNX tracing) the plain loop runs.

    >>> f = torch.ones(1, 4, 3, 3)
    >>> correlation(f, f, 1)[0, :, 1, 1].tolist()  # interior: every shift sees ones
    [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    """
    if f1.shape != f2.shape or f1.dim() != 4:
        raise ValueError(f"correlation: expected two equal (B, C, H, W) tensors, got {tuple(f1.shape)} and {tuple(f2.shape)}")
    md = int(max_disp)
    if _tracing():
        return _correlation_loop(f1, f2, md)
    if torch.is_grad_enabled() and (f1.requires_grad or f2.requires_grad):
        return _Correlation.apply(f1, f2, md)
    return _correlation_tiles(f1, f2, md)


def _tracing() -> bool:
    if torch.jit.is_tracing():
        return True
    compiler = getattr(torch, "compiler", None)
    return bool(compiler is not None and hasattr(compiler, "is_compiling") and compiler.is_compiling())


TILE = 16
"""Pixels of a row of ``f1`` per matrix product (16 measured best from 10 x 6 to 160 x 96 maps)."""


def _correlation_tiles(f1: torch.Tensor, f2: torch.Tensor, md: int) -> torch.Tensor:
    b, c, h, w = f1.shape
    d, span = 2 * md + 1, TILE + 2 * md
    pad = (-w) % TILE
    tiles = (w + pad) // TILE
    # (B, H, tiles, TILE, C): channels last, so each pixel's features are one row of a product
    a = F.pad(f1 * (1.0 / c), (0, pad)).permute(0, 2, 3, 1).reshape(b, h, tiles, TILE, c)
    f2p = F.pad(f2, (md, md + pad, md, md)).permute(0, 2, 3, 1)  # (B, H + 2md, W + pad + 2md, C)
    rows = []
    for dy in range(d):
        windows = f2p[:, dy : dy + h].unfold(2, span, TILE)  # (B, H, tiles, C, span), a view
        g = torch.matmul(a, windows).contiguous()  # (B, H, tiles, TILE, span)
        st = g.stride()
        # the band g[..., t, t + dx], dx in [0, 2md]: a strided view, no gather
        rows.append(g.as_strided((b, h, tiles, TILE, d), (st[0], st[1], st[2], st[3] + 1, 1)))
    out = torch.stack(rows, 4).reshape(b, h, tiles * TILE, d * d)[:, :, :w]
    out = out.permute(0, 3, 1, 2)  # (B, D, H, W)
    # in the features' layout, so that the concatenation and the next convolution convert nothing
    return out.contiguous(memory_format=torch.channels_last if _channels_last(f1) else torch.contiguous_format)


def _channels_last(x: torch.Tensor) -> bool:
    return x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()


def _correlation_loop(f1: torch.Tensor, f2: torch.Tensor, md: int) -> torch.Tensor:
    _, c, h, w = f1.shape
    f2p = F.pad(f2, (md, md, md, md))
    f1s = f1 * (1.0 / c)  # fold the normalisation into one operand once
    out = [
        (f1s * f2p[:, :, dy : dy + h, dx : dx + w]).sum(1)
        for dy in range(2 * md + 1)
        for dx in range(2 * md + 1)
    ]
    if _channels_last(f1):
        # channels-last features (the CPU inference path): the cost volume in the same layout, so
        # that the concatenation and the next convolution need no layout conversion
        return torch.stack(out, -1).permute(0, 3, 1, 2)
    return torch.stack(out, 1)


class _Correlation(torch.autograd.Function):
    @staticmethod
    def forward(ctx, f1: torch.Tensor, f2: torch.Tensor, md: int) -> torch.Tensor:
        ctx.md = md
        ctx.save_for_backward(f1, f2)
        return _correlation_tiles(f1, f2, md)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        f1, f2 = ctx.saved_tensors
        md = ctx.md
        _, c, h, w = f1.shape
        grad = grad * (1.0 / c)
        d = 2 * md + 1
        g1 = torch.zeros_like(f1) if ctx.needs_input_grad[0] else None
        g2p = f1.new_zeros(f1.shape[0], c, h + 2 * md, w + 2 * md) if ctx.needs_input_grad[1] else None
        f2p = F.pad(f2, (md, md, md, md)) if g1 is not None else None
        for dy in range(d):
            for dx in range(d):
                gk = grad[:, dy * d + dx].unsqueeze(1)
                if g1 is not None:
                    g1.addcmul_(gk, f2p[:, :, dy : dy + h, dx : dx + w])
                if g2p is not None:
                    g2p[:, :, dy : dy + h, dx : dx + w].addcmul_(gk, f1)
        g2 = None if g2p is None else g2p[:, :, md : md + h, md : md + w]
        return g1, g2, None


def base_grid(h: int, w: int, like: torch.Tensor) -> torch.Tensor:
    """(1, 2, H, W) pixel coordinates (x, y) in the dtype/device of ``like``."""
    ys = torch.arange(h, dtype=like.dtype, device=like.device)
    xs = torch.arange(w, dtype=like.dtype, device=like.device)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack((gx, gy), 0).unsqueeze(0)


def warp(x: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Backward-warp ``x`` by ``flow``: ``out[.., y, x] = x[.., y + v, x + u]`` (bilinear, zeros outside).

    Args:
        x: (B, C, H, W).
        flow: (B, 2, H, W), (u, v) in pixels of this resolution.
    Returns:
        (B, C, H, W), in the dtype of ``x`` (under autocast too).
    """
    _, _, h, w = x.shape
    coords = base_grid(h, w, flow) + flow
    # align_corners=True: pixel centres at -1 and 1, so pixel -> normalised is a plain scale.
    gx = coords[:, 0] * (2.0 / max(w - 1, 1)) - 1.0
    gy = coords[:, 1] * (2.0 / max(h - 1, 1)) - 1.0
    grid = torch.stack((gx, gy), -1)
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    # autocast samples in float32; the warped features keep the features' precision, so the
    # correlation that follows runs in it too (bf16 on the CPU: half the memory traffic, no casts)
    return out if out.dtype == x.dtype else out.to(x.dtype)


def resize_flow(flow: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of a (B, 2, h, w) flow to ``size`` with its values rescaled to the new pixels."""
    h, w = flow.shape[-2:]
    if (h, w) == tuple(size):
        return flow
    out = F.interpolate(flow, size=size, mode="bilinear", align_corners=False)
    # Python-scalar scales, not a host-made tensor: no host-to-device copy inside the forward,
    # so a CUDA graph can capture it (the same float32 products)
    return torch.cat((out[:, :1] * (size[1] / w), out[:, 1:] * (size[0] / h)), 1)


__all__ = ["base_grid", "correlation", "resize_flow", "warp"]
