"""The learning benchmark's peer: a plain CNN on the stacked frame pair (no flow, no tokens),
and the same CNN on classical optical flow (``flow-cnn``, ``cnn.input: flow``).

Four stride-2 stages of two 3x3 conv + BatchNorm + ReLU blocks (``cnn.channels``, by default
32 -> 256), adaptive average pooling to 3 x 5, then the same :class:`~xvo.model.heads.VOHead`
as XVO (pose + matrix Fisher); with ``aux: [audio]`` also XVO's audio decoder, reading the 3 x 5
pooled cells as tokens (the self-training recipe's audio task). It is what a new model has to
beat: if XVO, with its flow encoder, is no better than this at the same budget, the flow encoder
is not earning its cost.

With ``cnn.input: flow`` the body reads OpenCV's DIS flow between the two grey frames (computed
in :meth:`PlainCNN.features`, no gradient flows into it) and two channels of pixel coordinates,
so that a convolution knows where in the picture a flow vector lies (the focus of expansion, the
road below the horizon). Flow looks alike on synthetic and real pixels where the frames do not,
which is what carries rotation from the synthetic world to real video (docs/method.md).

>>> import torch
>>> from xvo.model import build_model, model_config
>>> net = build_model(model_config("plain-cnn")).eval()
>>> type(net).__name__, tuple(net(torch.rand(2, 6, 96, 160)).pose.shape)
('PlainCNN', (2, 6))
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn

from .config import ModelConfig
from .decoders import AudioDecoder
from .heads import VOHead
from .network import PoseNetwork, parameter_count

POOL = (3, 5)
FLOW_UNIT = 4.0
"""Pixels of flow that make one unit of the network's input (a typical driving step at 96 x 320)."""


def _block(cin: int, cout: int, stride: int) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class PlainCNN(PoseNetwork, architecture="plain-cnn"):
    """The peer network (module docstring): a CNN body, then the shared pose head."""

    def __init__(self, config: ModelConfig):
        super().__init__(config)
        layers, c = [], 6 if config.cnn.input == "frames" else 4 + int(config.cnn.texture)
        for ch in config.cnn.channels:
            layers += _block(c, ch, 2) + _block(ch, ch, 1)
            c = ch
        self.body = nn.Sequential(*layers, _pool(config.input_size, len(config.cnn.channels)), nn.Flatten(1))
        for m in self.body.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
        self.head = VOHead(config.head, c * POOL[0] * POOL[1])
        self.decoders = nn.ModuleDict()
        if "audio" in config.aux:  # the only decoder that needs no token grid: it reads the pooled cells
            self.decoders["audio"] = nn.Sequential(PooledTokens(c), AudioDecoder(config.audio, c, POOL[0] * POOL[1]))

    def forward(self, pair: torch.Tensor, aux: bool = True, flow: torch.Tensor | None = None,
                rescale_dis: bool | torch.Tensor = False, depth_gain: DepthGain | None = None,
                rescale_by_row: bool = False):
        """:meth:`PoseNetwork.forward`; ``flow`` (B, 2, H, W) pixels, NaN where DIS's should be used: a flow
        to read instead of DIS's (training on the synthetic world's exact flow, ``exact_flow_prob``);
        with ``rescale_dis`` (all pairs, or a (B,) mask of them), DIS's flow rescaled to it instead
        (:func:`rescale_to_exact`; ``rescale_by_row``: a gain per row);
        ``depth_gain``: the flow's translation part scaled (training, ``flow_depth_jitter``)."""
        if flow is None and depth_gain is None:
            return super().forward(pair, aux)
        if self.config.cnn.input != "flow":
            raise ValueError("PlainCNN: a flow input needs cnn.input: flow")
        x = flow_input(pair, flow, self.config.cnn.texture, rescale_dis, depth_gain, rescale_by_row)
        return self._outputs(self.body(x), aux)

    def features(self, pair: torch.Tensor) -> torch.Tensor:
        """(B, 6, H, W) in [0, 1] -> (B, C * 15) pooled features (centred input, or its flow)."""
        if self.config.cnn.input == "flow":
            return self.body(flow_input(pair, texture=self.config.cnn.texture))
        return self.body(pair - 0.5)

    def parameter_counts(self) -> dict[str, int]:
        n = parameter_count
        return {"body": n(self.body), "head": n(self.head), "teacher": n(self), "total": n(self)}


class PooledTokens(nn.Module):
    """(B, C * 15) flattened pooled map -> (B, 15, C): its 3 x 5 cells as tokens, as the audio
    decoder reads the XVO network's tokens."""

    def __init__(self, channels: int):
        super().__init__()
        self.channels = channels

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return features.view(len(features), self.channels, -1).transpose(1, 2)


def _pool(input_size: tuple[int, int], stages: int) -> nn.Module:
    """Average pooling of the body's map to POOL: a fixed window where the map divides evenly (the
    same windows as adaptive pooling, and ONNX can export it), adaptive pooling otherwise."""
    h, w = input_size
    for _ in range(stages):  # a 3 x 3 stride-2 convolution with padding 1 halves, rounding up
        h, w = (h + 1) // 2, (w + 1) // 2
    if h % POOL[0] == 0 and w % POOL[1] == 0:
        return nn.AvgPool2d((h // POOL[0], w // POOL[1]))
    return nn.AdaptiveAvgPool2d(POOL)


@dataclass(frozen=True)
class DepthGain:
    """A pair's flow as if the scene were nearer or farther in places: the flow minus the part the
    rotation alone makes (``rotation`` (B, 2, H, W) px, :func:`xvo.geometry.rotation_flow`) is
    multiplied by ``gain`` (B, 1, H, W). The translation's flow is inversely proportional to the
    depth, so a gain k is the same drive past a scene 1/k as deep there; the rotation's flow does
    not depend on the depth and is kept (:func:`xvo.train.flow_jitter.above_horizon_gain`)."""

    gain: torch.Tensor
    rotation: torch.Tensor

    def apply(self, flow: torch.Tensor) -> torch.Tensor:
        """(B, 2, H, W) flow in pixels -> the same with its translation part scaled."""
        rot = self.rotation.to(flow)
        return rot + self.gain.to(flow) * (flow - rot)


def flow_input(pair: torch.Tensor, exact: torch.Tensor | None = None, texture: bool = False,
               rescale_dis: bool | torch.Tensor = False, depth_gain: DepthGain | None = None,
               rescale_by_row: bool = False) -> torch.Tensor:
    """(B, 6, H, W) RGB pair in [0, 1] -> (B, 4, H, W): DIS flow (dx, dy) / FLOW_UNIT from frame 1
    to frame 2, then x and y in [-1, 1]. The flow is computed on the CPU without gradient.
    ``exact`` (B, 2, H, W) pixels replaces DIS's flow wherever it is not NaN (``rescale_dis``, True
    or a (B,) mask of pairs: DIS's flow of those pairs is rescaled to it instead,
    :func:`rescale_to_exact`, by row bands with ``rescale_by_row``); DIS runs only for the pairs that read some of it. ``depth_gain``:
    then the flow's translation part is scaled (:class:`DepthGain`). ``texture``: a fifth channel
    (B, 5, H, W), :func:`texture_strength` of frame 1, before the coordinates."""
    from .dis import dis_flow

    B, _, H, W = pair.shape
    grey = pair.detach().float().cpu().reshape(B, 2, 3, H, W)
    weights = torch.tensor([0.299, 0.587, 0.114]).view(1, 1, 3, 1, 1)
    g = (grey * weights).sum(2).mul_(255.0).round_().clamp_(0, 255).to(torch.uint8).numpy()
    if exact is None:
        rescale, need = torch.zeros(B, dtype=torch.bool), torch.ones(B, dtype=torch.bool)
    else:
        exact = exact.detach().float().cpu()
        rescale = torch.as_tensor(rescale_dis).cpu().bool().expand(B)
        need = rescale | torch.isnan(exact).flatten(1).any(1)  # a pair given an exact flow everywhere needs no DIS
    dis = torch.zeros(B, H, W, 2)
    if bool(need.any()):
        idx = need.nonzero()[:, 0].numpy()
        dis[need] = torch.from_numpy(dis_flow(np.ascontiguousarray(g[idx, 0]), np.ascontiguousarray(g[idx, 1])))
    flow = dis.permute(0, 3, 1, 2)
    if exact is not None:
        replaced = torch.where(torch.isnan(exact), flow, exact)
        bands = ROW_BANDS if rescale_by_row else 1
        flow = torch.where(rescale.view(-1, 1, 1, 1), rescale_to_exact(flow, exact, bands), replaced) \
            if bool(rescale.any()) else replaced
    if depth_gain is not None:
        flow = depth_gain.apply(flow)
    channels = [flow / FLOW_UNIT]
    if texture:
        channels.append(torch.from_numpy(texture_strength(g[:, 0]))[:, None])
    ys = torch.linspace(-1.0, 1.0, H).view(1, 1, H, 1).expand(B, 1, H, W)
    xs = torch.linspace(-1.0, 1.0, W).view(1, 1, 1, W).expand(B, 1, H, W)
    return torch.cat((*channels, xs, ys), 1).to(device=pair.device, dtype=pair.dtype)


MIN_EXACT_FLOW = 0.5
"""Pixels of exact flow below which a pixel does not count in DIS's gain (its ratio is noise)."""


ROW_BANDS = 6
"""Horizontal bands of a frame that get a DIS gain each (``rescale_by_row``)."""
MIN_BAND_SHARE = 0.05
"""Share of a band's pixels that must count for the band to get a gain of its own."""


def rescale_to_exact(dis: torch.Tensor, exact: torch.Tensor, bands: int = 1) -> torch.Tensor:
    """(B, 2, H, W) DIS flow divided, pair by pair, by the share of the exact motion it reads: the
    median over pixels with an exact flow of at least MIN_EXACT_FLOW of (DIS . exact) / |exact|^2,
    clamped to [0.2, 5]. Pairs whose exact flow is NaN everywhere (or has no such pixel) keep DIS's.

    ``bands`` > 1: a gain per row instead, the median of each of ``bands`` horizontal bands
    (a band with under MIN_BAND_SHARE of its pixels counting takes the whole frame's), linear
    between the bands' middle rows. DIS reads a large motion (the near road's) shorter than a small
    one, so one gain per pair leaves the bottom of the frame short and the top long.

    >>> exact = torch.ones(1, 2, 4, 4)
    >>> rescale_to_exact(0.5 * exact, exact).mean().item()  # DIS read half the motion
    1.0
    >>> exact = torch.ones(1, 2, 8, 4); dis = exact.clone(); dis[:, :, 4:] = 0.5  # the lower half read short
    >>> rescale_to_exact(dis, exact)[0, 0, [0, -1], 0].tolist()  # one gain: the top too long
    [2.0, 1.0]
    >>> rescale_to_exact(dis, exact, bands=2)[0, 0, [0, -1], 0].tolist()  # top and bottom right
    [1.0, 1.0]
    """
    out = dis.clone()
    valid = ~torch.isnan(exact).any(1)  # (B, H, W)
    e = torch.nan_to_num(exact)
    norm2 = (e * e).sum(1)
    along = (dis * e).sum(1) / norm2.clamp(min=1e-12)
    use = valid & (norm2 >= MIN_EXACT_FLOW**2)
    H, W = dis.shape[-2:]
    edges = np.linspace(0, H, bands + 1).round().astype(int)
    centres = (edges[:-1] + edges[1:] - 1) / 2.0
    for b in range(len(dis)):
        if not bool(use[b].any()):
            continue
        whole = float(along[b][use[b]].median().clamp(0.2, 5.0))
        if bands == 1:
            out[b] = dis[b] / whole
            continue
        gains = []
        for y0, y1 in zip(edges[:-1], edges[1:], strict=True):
            m = use[b, y0:y1]
            enough = int(m.sum()) >= max(1, MIN_BAND_SHARE * (y1 - y0) * W)
            gains.append(float(along[b, y0:y1][m].median().clamp(0.2, 5.0)) if enough else whole)
        per_row = torch.from_numpy(np.interp(np.arange(H), centres, gains)).to(dis)
        out[b] = dis[b] / per_row.view(1, H, 1)
    return out


TEXTURE_BLOCK = 5
"""Window (px) of the structure tensor: about DIS's patch at the input size."""


def texture_strength(grey: np.ndarray) -> np.ndarray:
    """(B, H, W) uint8 grey -> (B, H, W) float32 local texture: log(1 + lambda_min) / 10, with lambda_min the
    smaller eigenvalue of the structure tensor over TEXTURE_BLOCK px (OpenCV's cornerMinEigenVal on
    [0, 255] grey). 0 on a flat or one-directional patch (the aperture problem: no flow can be read
    there), about 0.4-0.8 on a textured one.

    >>> flat = np.full((1, 16, 16), 128, np.uint8)
    >>> noisy = np.random.default_rng(0).integers(0, 255, (1, 16, 16), dtype=np.uint8)
    >>> float(texture_strength(flat).max()), bool(texture_strength(noisy)[0, 4:-4, 4:-4].min() > 0.3)
    (0.0, True)
    """
    import cv2

    out = np.empty(grey.shape, np.float32)
    for b in range(len(grey)):
        lam = cv2.cornerMinEigenVal(np.ascontiguousarray(grey[b]).astype(np.float32), TEXTURE_BLOCK, 3)
        out[b] = np.log1p(np.maximum(lam, 0.0)) / 10.0
    return out


__all__ = ["FLOW_UNIT", "DepthGain", "PlainCNN", "PooledTokens", "flow_input", "rescale_to_exact", "texture_strength"]
