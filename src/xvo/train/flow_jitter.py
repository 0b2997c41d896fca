"""Scene-depth jitter above the horizon, for networks that read optical flow (``flow_depth_jitter``).

A network that maps flow to metres learns how much flow a metre of driving makes in each part of
the picture. Below the horizon the road fixes that: its depth follows from the camera height
alone. Above it, the flow per metre depends on how near the trees and facades stand, which
differs from one street to the next and between the synthetic world and real towns. The
shipped model read real KITTI 07 about 1.2x too far, and its speed followed the flow in the
upper third of the frame most (docs/benchmarks.md, "Real frames": where real streets make more
flow). Scaling the translation's flow above the horizon by a random factor per pair, with the
label unchanged, is the same drive past a nearer or farther upper scene; the network then has
to take the speed from what does not vary: the road, and the rotation from the flow field's shape.

>>> import torch
>>> K = torch.tensor([[[100.0, 0.0, 15.5], [0.0, 100.0, 7.5], [0.0, 0.0, 1.0]]])
>>> g = above_horizon_gain(K, torch.tensor([True]), (16, 32), 2.0, torch.Generator().manual_seed(0))
>>> g.shape, bool(g[0, 0, -1].eq(1).all()), 0.5 <= float(g[0, 0, 0, 0]) <= 2.0  # road rows keep their flow
(torch.Size([1, 1, 16, 32]), True, True)
"""

from __future__ import annotations

import torch

from ..geometry import rotation_flow
from ..model.peer import DepthGain

HORIZON_RAMP = 0.05
"""Fraction of the frame's height over which the gain blends from 1 (at the horizon) to its
pair's value, so that objects across the horizon see no edge in their flow."""


def above_horizon_gain(K: torch.Tensor, valid: torch.Tensor, size: tuple[int, int], max_gain: float,
                       generator: torch.Generator) -> torch.Tensor:
    """(B, 3, 3) intrinsics at the input size, (B,) which are known -> (B, 1, H, W) gain: 1 on and
    below the horizon row (cy), k above it, with log k uniform in [-log max_gain, log max_gain]
    per pair; 1 everywhere for pairs without intrinsics."""
    B, (H, W) = len(K), size
    log_k = (2 * torch.rand(B, generator=generator, dtype=torch.float64) - 1) * torch.log(torch.tensor(max_gain))
    log_k = torch.where(valid.cpu().bool(), log_k, torch.zeros_like(log_k))
    rows = torch.arange(H, dtype=torch.float64)
    ramp = max(1.0, HORIZON_RAMP * H)
    weight = ((K[:, 1, 2].double().cpu()[:, None] - rows[None]) / ramp).clamp(0.0, 1.0)  # (B, H)
    gain = torch.exp(weight * log_k[:, None])
    return gain[:, None, :, None].expand(B, 1, H, W).float()


def depth_jitter(batch: dict, size: tuple[int, int], max_gain: float, generator: torch.Generator) -> DepthGain:
    """The :class:`~xvo.model.peer.DepthGain` of a training batch (it needs the items' ``K``,
    ``K_valid`` and ground-truth rotation ``R``; pairs without a pose or intrinsics keep their flow)."""
    valid = batch["K_valid"].bool() & batch["pose_valid"].bool()
    K = torch.where(valid[:, None, None], batch["K"].double(), torch.eye(3, dtype=torch.float64))
    rot = rotation_flow(batch["R"].double(), K, *size).permute(0, 3, 1, 2)
    return DepthGain(above_horizon_gain(K, valid, size, max_gain, generator), rot.float())


__all__ = ["HORIZON_RAMP", "above_horizon_gain", "depth_jitter"]
