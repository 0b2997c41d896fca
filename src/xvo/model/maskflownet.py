"""The released XVO encoder as a function (``encoder.variant: maskflownet``): what the authors'
checkpoints compute, so that ``xvo import xvo-official`` reproduces their model exactly.

It has the same building blocks as :mod:`xvo.model.encoder` (pyramids, DenseNet estimators,
up-sampling deconvolutions, the occlusion-aware warp's parameters) but runs them the way
MaskFlownet does (docs/model.md, "Released checkpoints"):

- flows are in MaskFlownet units: a value f means ``f * flow_scale / stride`` pixels of its
  level (``flow_scale`` = 20), channel 0 vertical, channel 1 horizontal; going one level finer
  keeps the value (no x2);
- flows and masks go up a level by MaskFlownet's linear up-sampling (:func:`upsample_linear`),
  which puts input sample i at output i * f, unlike ``F.interpolate``;
- warping is a 3x3 deformable convolution whose nine taps all move by the flow at the output
  pixel (:func:`deform_conv_shared_offset`), followed by LeakyReLU; correlations go through
  LeakyReLU too;
- the stage-1 estimator at 1/4 has no mask head: the mask there is the up-sampled 1/8 mask;
- stage 2 runs a second pyramid on [frame 1, 0] and [frame 2 warped by the stage-1 flow,
  sigmoid(mask) - 0.5], correlates it WITHOUT warping, and warps the stage-1 features of
  frame 2 by the running stage-2 flow; at 1/2 ... 1/8 it reads frame 1's stage-1 features in
  place of frame 2's at 1/4 and 1/8 (a quirk of the released code, kept for its weights);
- it stops at 1/4 with [frame-1 level-2 features | up-sampled features | warped-feature
  correlation | stage-2 pyramid correlation | stage-2 flow | stage-1 flow] (102 channels).

Everything is plain PyTorch (grid sampling, convolutions): CPU, GPU and ONNX alike.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import EncoderConfig
from .correlation import correlation
from .encoder import DenseEstimator, Pyramid, Stage1, UpFeat, init_msra

STRIDES = {6: 64, 5: 32, 4: 16, 3: 8, 2: 4}
"""Pyramid level -> its stride w.r.t. the input."""


def _leaky(x: torch.Tensor) -> torch.Tensor:
    return F.leaky_relu(x, 0.1)


def upsample_linear(x: torch.Tensor, factor: int) -> torch.Tensor:
    """MaskFlownet's up-sampling: (B, C, h, w) -> (B, C, h * f, w * f).

    Along each axis ``out[i * f + r] = (1 - r / f) * x[i] + (r / f) * x[i + 1]``, the last
    sample repeated past the edge (the released code does this with a triangle-kernel
    transposed convolution on a replicate-padded input).

    >>> upsample_linear(torch.tensor([[[[0.0, 2.0]]]]), 2)[0, 0, 0].tolist()
    [0.0, 1.0, 2.0, 2.0]
    """
    if factor == 1:
        return x
    r = torch.arange(factor, dtype=x.dtype, device=x.device) / factor
    for dim in (2, 3):
        n = x.shape[dim]
        nxt = torch.cat((x.narrow(dim, 1, n - 1), x.narrow(dim, n - 1, 1)), dim)
        shape = [1] * (x.dim() + 1)
        shape[dim + 1] = factor
        w = r.view(shape)
        x = (x.unsqueeze(dim + 1) * (1 - w) + nxt.unsqueeze(dim + 1) * w).flatten(dim, dim + 1)
    return x


def _up(x: torch.Tensor, factor: int, size: tuple[int, ...]) -> torch.Tensor:
    """:func:`upsample_linear`, cropped to ``size`` (rows, cols): inputs whose sides are not
    multiples of 64, which the released code cannot run, go through like the deconvolutions."""
    return upsample_linear(x, factor)[..., : size[0], : size[1]]


def _sample(x: torch.Tensor, gy: torch.Tensor, gx: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of x (B, C, H, W) at pixel coordinates (B, h, w), zero outside."""
    h, w = x.shape[-2:]
    grid = torch.stack((2.0 * gx / max(w - 1, 1) - 1.0, 2.0 * gy / max(h - 1, 1) - 1.0), -1)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def _pixel_grid(flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 2, h, w) (dy, dx) -> absolute pixel coordinates y + dy, x + dx, each (B, h, w)."""
    h, w = flow.shape[-2:]
    ys = torch.arange(h, dtype=flow.dtype, device=flow.device).view(1, h, 1)
    xs = torch.arange(w, dtype=flow.dtype, device=flow.device).view(1, 1, w)
    return ys + flow[:, 0], xs + flow[:, 1]


def deform_conv_shared_offset(x: torch.Tensor, offset: torch.Tensor, weight: torch.Tensor,
                              bias: torch.Tensor | None) -> torch.Tensor:
    """3x3 deformable convolution (stride 1, padding 1) whose nine taps share one offset.

    ``out[o, p] = bias[o] + sum_{c, k} weight[o, c, k] * x[c](p + k - 1 + offset(p))`` with
    bilinear sampling that reads zeros outside ``x``: torchvision's ``deform_conv2d`` with the
    offset repeated for every tap, as the released code calls it.

    Args:
        x: (B, C, H, W) features.
        offset: (B, 2, H, W) pixels, channel 0 vertical, 1 horizontal.
        weight: (O, C, 3, 3); bias: (O,) or None.
    Returns:
        (B, O, H, W).
    """
    gy, gx = _pixel_grid(offset)
    taps = [_sample(x, gy + (ky - 1), gx + (kx - 1)) for ky in range(3) for kx in range(3)]
    stacked = torch.stack(taps, 2).flatten(1, 2)  # (B, C * 9, H, W), index c * 9 + k like the weight
    return F.conv2d(stacked, weight.reshape(weight.shape[0], -1, 1, 1), bias)


def warp_valid(x: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Backward warp of x (B, C, H, W) by a (dy, dx) pixel flow (B, 2, H, W); pixels whose
    sample reaches outside the image (any bilinear corner) are set to 0, as MaskFlownet does."""
    gy, gx = _pixel_grid(flow)
    valid = _sample(torch.ones_like(x[:, :1]), gy, gx) >= 0.9999
    return _sample(x, gy, gx) * valid


class ReleasedStage1(Stage1):
    """MaskFlownet-S as the released code runs it; parameters as :class:`~xvo.model.encoder.Stage1`
    except that the 1/4 estimator has no mask head (``warps[i].conv`` holds the deformable
    convolution's weights, ``warps[i].tradeoff`` MaskFlownet's ``conv{l}f``)."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__(cfg)
        last = self.estimators[-1]
        self.estimators[-1] = DenseEstimator(last.convs[0][0].in_channels, cfg.dense, mask=False)
        self.scale = cfg.flow_scale

    def forward(self, im1: torch.Tensor, im2: torch.Tensor):
        """Frames (B, 3, H, W) -> (frame-1 pyramid, frame-2 pyramid, per-level flows 1/64 ... 1/4
        (the last after the context network), the 1/4 mask logits)."""
        p1, p2 = self.pyramid(im1), self.pyramid(im2)
        return (p1, p2, *self.flow_from_pyramids(p1, p2))

    def flow_from_pyramids(self, p1: list[torch.Tensor], p2: list[torch.Tensor]):
        """The frames' pyramids -> (per-level flows 1/64 ... 1/4, the 1/4 mask logits)."""
        flows: list[torch.Tensor] = []
        flow = mask = x = None
        for i, level in enumerate(range(6, 1, -1)):
            c1, c2 = p1[level - 1], p2[level - 1]
            if i == 0:
                x, flow, mask = self.estimators[0](_leaky(correlation(c1, c2, self.md)))
                flows.append(flow)
                continue
            size = tuple(c1.shape[-2:])
            up = self.upfeats[i - 1](x, size)
            flow, mask = _up(flow, 2, size), _up(mask, 2, size)
            occ = self.warps[i - 1]
            warped = deform_conv_shared_offset(c2, flow * (self.scale / STRIDES[level]), occ.conv.weight, occ.conv.bias)
            warped = _leaky(warped * torch.sigmoid(mask) + occ.tradeoff(up))
            x = torch.cat((_leaky(correlation(c1, warped, self.md)), c1, up, flow), 1)
            x, dflow, level_mask = self.estimators[i](x)
            flow = flow + dflow
            if level_mask is not None:  # the 1/4 level keeps the up-sampled 1/8 mask
                mask = level_mask
            flows.append(flow)
        flows[-1] = flow + self.context(x)
        return flows, mask


class ReleasedStage2(nn.Module):
    """The released stage 2, cut at 1/4 (its 1/4 estimator and context network never run and
    are not built)."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        ch, nd, uf = cfg.pyramid, (2 * cfg.md2 + 1) ** 2, cfg.upfeat
        self.md, self.scale = cfg.md2, cfg.flow_scale
        self.pyramid = Pyramid(4, ch)
        init_msra(self.pyramid)
        self.estimators = nn.ModuleList()  # levels 6 ... 3
        self.upfeats = nn.ModuleList()  # into levels 5 ... 2
        for i, level in enumerate(range(6, 2, -1)):
            od = 2 * nd + 2 if i == 0 else 2 * nd + ch[level - 1] + uf + 4
            est = DenseEstimator(od, cfg.dense, mask=False)
            self.estimators.append(est)
            self.upfeats.append(UpFeat(est.out_channels, uf))
        # deformable 3x3 convs on the stage-1 features of frame 2, levels 6 ... 2
        self.deforms = nn.ModuleList(nn.Conv2d(ch[level - 1], ch[level - 1], 3, padding=1) for level in range(6, 1, -1))
        init_msra(self.deforms, slope=1.0)
        self.out_channels = ch[1] + uf + 2 * nd + 4

    def forward(self, im1: torch.Tensor, im2: torch.Tensor, p1: list[torch.Tensor], p2: list[torch.Tensor],
                flows1: list[torch.Tensor], mask1: torch.Tensor) -> torch.Tensor:
        """Frames (B, 3, H, W) and stage 1's outputs -> the (B, out_channels, H/4, W/4) map."""
        full = tuple(im1.shape[-2:])
        mask0 = torch.sigmoid(_up(mask1, 4, full)) - 0.5
        im2w = warp_valid(im2, _up(flows1[-1], 4, full) * self.scale)
        q1 = self.pyramid(torch.cat((im1, torch.zeros_like(mask0)), 1))
        q2 = self.pyramid(torch.cat((im2w, mask0), 1))
        # the released code lists frame 1's features as frame 2's at levels 2 and 3
        p2 = [p2[0], p1[1], p1[2], p2[3], p2[4], p2[5]]
        flow = x = None
        for i, level in enumerate(range(6, 1, -1)):
            c1, s1 = p1[level - 1], flows1[i]
            if i == 0:
                flow = s1
            else:
                up = self.upfeats[i - 1](x, tuple(c1.shape[-2:]))
                flow = _up(flow, 2, tuple(c1.shape[-2:]))
            dc = self.deforms[i]
            warped = _leaky(deform_conv_shared_offset(p2[level - 1], flow * (self.scale / STRIDES[level]),
                                                      dc.weight, dc.bias))
            corr_u = _leaky(correlation(c1, warped, self.md))
            corr_v = _leaky(correlation(q1[level - 1], q2[level - 1], self.md))
            if i == 0:
                x = torch.cat((corr_u, corr_v, flow), 1)
            else:
                x = torch.cat((c1, up, corr_u, corr_v, flow, s1), 1)
            if level == 2:
                return x
            x, dflow, _ = self.estimators[i](x)
            flow = flow + dflow
        raise AssertionError("unreachable")


__all__ = ["ReleasedStage1", "ReleasedStage2", "deform_conv_shared_offset", "upsample_linear", "warp_valid"]
