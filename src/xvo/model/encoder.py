"""MaskFlownet-style two-stage flow encoder cut at 1/4 resolution (docs/method.md, docs/model.md).

Stage 1: a 6-level feature pyramid shared by both frames; coarse to fine (1/64 ... 1/4), the
frame-2 features are warped by the up-sampled flow, modulated by the occlusion mask and a
learned trade-off term (MaskFlownet's asymmetric occlusion-aware feature matching), matched
against frame 1 with a local correlation (md 4, 81 channels), and a DenseNet-style estimator
predicts a residual flow and a mask. A dilated context network refines the 1/4 flow.

Stage 2: a second pyramid on [frame 1, 0] and [frame 2 warped by the stage-1 flow, mask];
per level two correlations (md 2, 25 channels each): stage-2 features against warped stage-2
features, and stage-1 features against stage-1 features warped by the total flow. It stops
at 1/4, where it outputs the concatenation

    [frame-1 level-2 features | corr (stage 2) | corr (stage 1) | up-sampled features |
     up-sampled residual flow | stage-1 flow]

(32 + 25 + 25 + 16 + 2 + 2 = 102 channels for ``paper``). MaskFlownet's deformable warping
is replaced by bilinear grid sampling followed by a 3x3 conv (the same parameters and an
exact equivalent when the flow is locally constant), so no custom CUDA kernel is needed.
Flows are in pixels of their own pyramid level; every estimate is a residual on the
up-sampled coarser one.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import EncoderConfig
from .correlation import correlation, resize_flow, warp


def init_msra(module: nn.Module, slope: float = 0.1) -> None:
    """He (MSRA) init for every conv in ``module``, biases zero.

    PyTorch's default conv init shrinks the signal by ~sqrt(3) per layer: through the 18-conv
    pyramid the encoder output hardly depends on the input and nothing can be learned.
    """
    gain = math.sqrt(2.0 / (1.0 + slope**2))
    for m in module.modules():
        if isinstance(m, (nn.Conv1d, nn.Conv2d, nn.ConvTranspose2d)):
            k = math.prod(m.kernel_size)
            if isinstance(m, nn.ConvTranspose2d):  # each output sees in * k / stride^2 inputs
                fan_in = m.in_channels * k / math.prod(m.stride)
            else:
                fan_in = m.in_channels // m.groups * k
            nn.init.normal_(m.weight, std=gain / math.sqrt(fan_in))
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def conv(cin: int, cout: int, k: int = 3, stride: int = 1, dilation: int = 1, act: bool = True) -> nn.Module:
    layer = nn.Conv2d(cin, cout, k, stride, padding=dilation * (k - 1) // 2, dilation=dilation)
    return nn.Sequential(layer, nn.LeakyReLU(0.1)) if act else layer


class Pyramid(nn.Module):
    """Six levels (1/2 ... 1/64) of three 3x3 convs + LeakyReLU(0.1), the first with stride 2."""

    def __init__(self, cin: int, channels: list[int]):
        super().__init__()
        levels, c = [], cin
        for ch in channels:
            levels.append(nn.Sequential(conv(c, ch, stride=2), conv(ch, ch), conv(ch, ch)))
            c = ch
        self.levels = nn.ModuleList(levels)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(B, cin, H, W) -> [level 1 (B, c1, H/2, W/2), ..., level 6 (B, c6, H/64, W/64)]."""
        out = []
        for level in self.levels:
            x = level(x)
            out.append(x)
        return out


class DenseEstimator(nn.Module):
    """DenseNet-style block: every conv sees the concatenation of the input and all previous outputs."""

    def __init__(self, cin: int, growth: list[int], mask: bool = True):
        super().__init__()
        self.convs = nn.ModuleList()
        c = cin
        for g in growth:
            self.convs.append(conv(c, g))
            c += g
        self.out_channels = c
        self.flow = nn.Conv2d(c, 2, 3, padding=1)
        self.mask = nn.Conv2d(c, 1, 3, padding=1) if mask else None
        init_msra(self)
        for head in (self.flow, self.mask):  # start from ~zero flow and an open (0.5) mask
            if head is not None:
                head.weight.data.mul_(0.1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(B, cin, h, w) -> features (B, out_channels, h, w), flow (B, 2, h, w), mask logits
        (B, 1, h, w) (``None`` for an estimator built with ``mask=False``)."""
        for c in self.convs:
            x = torch.cat((c(x), x), 1)
        if self.mask is None:
            return x, self.flow(x), None
        # one convolution for both heads: oneDNN runs a 1- or 2-channel output about as slowly as
        # a 3-channel one (8.5 ms each at 579 x 96 x 160 in bf16), so the pair costs half
        weight = torch.cat((self.flow.weight, self.mask.weight))
        out = F.conv2d(x, weight, torch.cat((self.flow.bias, self.mask.bias)), padding=1)
        return x, out[:, :2], out[:, 2:]


class OcclusionWarp(nn.Module):
    """warp(f2, flow) -> 3x3 conv, times sigmoid(mask), plus a trade-off term from the up-sampled features."""

    def __init__(self, channels: int, upfeat: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=1)
        self.tradeoff = nn.Conv2d(upfeat, channels, 3, padding=1)
        init_msra(self, slope=1.0)  # linear layers

    def forward(self, f2: torch.Tensor, flow: torch.Tensor, mask: torch.Tensor, upfeat: torch.Tensor) -> torch.Tensor:
        return self.conv(warp(f2, flow)) * torch.sigmoid(mask) + self.tradeoff(upfeat)


class UpFeat(nn.Module):
    """4x4 transposed conv, stride 2, cropped to the finer level's size (odd sizes allowed)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.deconv = nn.ConvTranspose2d(cin, cout, 4, 2, 1)
        self.act = nn.LeakyReLU(0.1)
        init_msra(self)

    def forward(self, x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        return self.act(self.deconv(x))[..., : size[0], : size[1]]


def _upsample(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


class Stage1(nn.Module):
    """Coarse-to-fine flow from 1/64 to 1/4 with correlation md1, plus the context network."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        ch, nd, uf = cfg.pyramid, (2 * cfg.md1 + 1) ** 2, cfg.upfeat
        self.md = cfg.md1
        self.pyramid = Pyramid(3, ch)
        init_msra(self.pyramid)
        self.estimators = nn.ModuleList()  # index 0 = level 6 ... 4 = level 2
        self.upfeats = nn.ModuleList()
        self.warps = nn.ModuleList()
        for i, level in enumerate(range(6, 1, -1)):
            c = ch[level - 1]
            od = nd if i == 0 else nd + c + uf + 2
            est = DenseEstimator(od, cfg.dense)
            self.estimators.append(est)
            if level > 2:
                self.upfeats.append(UpFeat(est.out_channels, uf))
                self.warps.append(OcclusionWarp(ch[level - 2], uf))
        dil = [1, 2, 4, 8, 16, 1]
        layers, c = [], self.estimators[-1].out_channels
        for k, g in enumerate(cfg.context):
            layers.append(conv(c, g, dilation=dil[k % len(dil)]))
            c = g
        layers.append(nn.Conv2d(c, 2, 3, padding=1))
        self.context = nn.Sequential(*layers)
        init_msra(self.context)
        layers[-1].weight.data.mul_(0.1)

    def forward(self, im1: torch.Tensor, im2: torch.Tensor, level_flows: list[torch.Tensor] | None = None):
        """Frames (B, 3, H, W) -> (pyramids of both frames, flow at 1/4 (B, 2, H/4, W/4), mask logits
        (B, 1, H/4, W/4), the 1/4 estimator's dense features (B, dense_out, H/4, W/4)).

        ``level_flows``, when given, receives the flow of every level, 1/64 to 1/4 (before the
        context network), each in its own level's pixels: flow pre-training supervises them all."""
        p1, p2 = self.pyramid(im1), self.pyramid(im2)
        return (p1, p2, *self.flow_from_pyramids(p1, p2, level_flows))

    def flow_from_pyramids(self, p1: list[torch.Tensor], p2: list[torch.Tensor],
                           level_flows: list[torch.Tensor] | None = None):
        """:meth:`forward` from the frames' pyramids (each as :meth:`Pyramid.forward` returns them):
        (flow at 1/4, mask logits, the 1/4 estimator's features). A frame sequence computes each
        frame's pyramid once and pairs them up (frame t is the second image of pair t-1 and the
        first of pair t: ``xvo.stream``)."""
        flow = mask = x = None
        for i, level in enumerate(range(6, 1, -1)):
            c1, c2 = p1[level - 1], p2[level - 1]
            size = tuple(c1.shape[-2:])
            if i == 0:
                x = correlation(c1, c2, self.md)
                x, dflow, mask = self.estimators[i](x)
                flow = dflow
                if level_flows is not None:
                    level_flows.append(flow)
                continue
            up = self.upfeats[i - 1](x, size)
            flow_up, mask_up = resize_flow(flow, size), _upsample(mask, size)
            warped = self.warps[i - 1](c2, flow_up, mask_up, up)
            x = torch.cat((correlation(c1, warped, self.md), c1, up, flow_up), 1)
            x, dflow, mask = self.estimators[i](x)
            flow = flow_up + dflow
            if level_flows is not None:
                level_flows.append(flow)
        flow = flow + self.context(x)
        return flow, mask, x


class Stage2(nn.Module):
    """Refinement on [frame 1, 0] vs [frame 2 warped by the stage-1 flow, mask], cut at 1/4."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        ch, nd, uf = cfg.pyramid, (2 * cfg.md2 + 1) ** 2, cfg.upfeat
        self.md = cfg.md2
        self.pyramid = Pyramid(4, ch)
        init_msra(self.pyramid)
        self.estimators = nn.ModuleList()  # levels 6 ... 3
        self.upfeats = nn.ModuleList()
        self.warps = nn.ModuleList()
        for i, level in enumerate(range(6, 2, -1)):
            c = ch[level - 1]
            od = 2 * nd if i == 0 else 2 * nd + c + uf + 2
            est = DenseEstimator(od, cfg.dense)
            self.estimators.append(est)
            self.upfeats.append(UpFeat(est.out_channels, uf))
            self.warps.append(OcclusionWarp(ch[level - 2], uf))
        self.out_channels = ch[1] + 2 * nd + uf + 4

    def forward(self, im1, im2, p1, p2, flow1, mask1) -> torch.Tensor:
        """Returns the (B, out_channels, H/4, W/4) encoder map."""
        full = tuple(im1.shape[-2:])
        m = torch.sigmoid(_upsample(mask1, full))
        im2w = warp(im2, resize_flow(flow1, full))
        q1 = self.pyramid(torch.cat((im1, torch.zeros_like(m)), 1))
        q2 = self.pyramid(torch.cat((im2w, m), 1))
        res = mask = x = up = None
        for i, level in enumerate(range(6, 1, -1)):
            y1, y2 = q1[level - 1], q2[level - 1]
            size = tuple(y1.shape[-2:])
            s1 = resize_flow(flow1, size)  # stage-1 flow in this level's pixels
            if i == 0:
                corr_y = correlation(y1, y2, self.md)
                corr_s = correlation(p1[level - 1], warp(p2[level - 1], s1), self.md)
                x, res, mask = self.estimators[i](torch.cat((corr_y, corr_s), 1))
                continue
            up = self.upfeats[i - 1](x, size)
            res_up, mask_up = resize_flow(res, size), _upsample(mask, size)
            corr_y = correlation(y1, self.warps[i - 1](y2, res_up, mask_up, up), self.md)
            corr_s = correlation(p1[level - 1], warp(p2[level - 1], s1 + res_up), self.md)
            x = torch.cat((y1, corr_y, corr_s, up, res_up), 1)
            if level == 2:
                return torch.cat((x, s1), 1)
            x, dres, mask = self.estimators[i](x)
            res = res_up + dres
        raise AssertionError("unreachable")


class FlowEncoder(nn.Module):
    """(B, 6, H, W) frame pair in [0, 1] -> (B, 102, H/4, W/4) for ``paper``.

    ``cfg.stages == 1`` (MaskFlownet-S): [1/4 estimator features | occlusion-mask logits |
    refined stage-1 flow]. Either way the map ends with the stage-1 flow (2 channels, pixels of
    the 1/4 grid)."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.variant = cfg.variant
        if cfg.variant == "maskflownet":
            from .maskflownet import ReleasedStage1, ReleasedStage2

            self.stage1, self.stage2 = ReleasedStage1(cfg), ReleasedStage2(cfg)
        else:
            self.stage1 = Stage1(cfg)
            if cfg.stages == 2:
                self.stage2 = Stage2(cfg)
        self.stages = cfg.stages
        if cfg.stages == 2:
            self.out_channels = self.stage2.out_channels
        else:
            self.out_channels = self.stage1.estimators[-1].out_channels + 3

    def forward(self, pair: torch.Tensor, level_flows: list[torch.Tensor] | None = None) -> torch.Tensor:
        """(B, 6, H, W) -> the encoder map; ``level_flows`` receives stage 1's per-level flows."""
        im1, im2 = pair[:, :3], pair[:, 3:]
        return self.forward_pyramids(im1, im2, self.frame_pyramid(im1), self.frame_pyramid(im2), level_flows)

    def frame_pyramid(self, frames: torch.Tensor) -> list[torch.Tensor]:
        """(F, 3, H, W) frames in [0, 1] -> their stage-1 feature pyramids, [level 1 (F, c1, H/2, W/2),
        ..., level 6 (F, c6, H/64, W/64)]: the part of the encoder that sees one frame alone."""
        return self.stage1.pyramid(frames)

    def forward_pyramids(self, im1: torch.Tensor, im2: torch.Tensor, p1: list[torch.Tensor], p2: list[torch.Tensor],
                         level_flows: list[torch.Tensor] | None = None) -> torch.Tensor:
        """:meth:`forward` of the pairs (im1, im2), each (B, 3, H, W), given their :meth:`frame_pyramid`
        outputs ``p1`` and ``p2`` (batch B each): the encoder map."""
        if self.variant == "maskflownet":  # stage 2 reads every stage-1 level's flow
            flows, mask = self.stage1.flow_from_pyramids(p1, p2)
            return self.stage2(im1, im2, p1, p2, flows, mask)
        flow, mask, feats = self.stage1.flow_from_pyramids(p1, p2, level_flows)
        return self._finish(im1, im2, p1, p2, flow, mask, feats)

    def _finish(self, im1, im2, p1, p2, flow, mask, feats) -> torch.Tensor:
        if self.stages == 1:
            return torch.cat((feats, mask, flow), 1)
        return self.stage2(im1, im2, p1, p2, flow, mask)


class PairStem(nn.Module):
    """Early fusion: (B, 6, H, W) stacked pair -> (B, c2, H/4, W/4), two stride-2 stages of two
    3x3 conv + BatchNorm + ReLU (the first of each with stride 2), sizes rounded up like the pyramid's."""

    def __init__(self, channels: list[int]):
        super().__init__()
        layers, c = [], 6
        for ch in channels:
            for stride in (2, 1):
                layers += [nn.Conv2d(c, ch, 3, stride, 1, bias=False), nn.BatchNorm2d(ch), nn.ReLU(inplace=True)]
                c = ch
        self.body = nn.Sequential(*layers)
        self.out_channels = c
        for m in self.body.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")

    def forward(self, pair: torch.Tensor) -> torch.Tensor:
        return self.body(pair - 0.5)


__all__ = ["DenseEstimator", "FlowEncoder", "PairStem", "OcclusionWarp", "Pyramid", "Stage1", "Stage2", "conv", "init_msra"]
