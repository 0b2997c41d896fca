"""VO head: flattened tokens -> FC -> act -> FC -> act -> 6 pose numbers and 9 matrix-Fisher parameters.

With ``translation_sigma`` a seventh output, log sigma, gives the translation's uncertainty.
The paper's head is ``act = tanh`` with no normalisation. ``norm`` adds a BatchNorm or LayerNorm
before each activation and ``activation="gelu"`` avoids saturation; ``standardize`` makes the 6 pose outputs
z-scores of the training labels (``pose_mean`` / ``pose_std`` buffers, saved with the weights).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from .config import HeadConfig
from .runtime import float32_block


def _hidden(cfg: HeadConfig, cin: int) -> list[nn.Module]:
    layers: list[nn.Module] = [nn.Linear(cin, cfg.hidden)]
    if cfg.norm == "layer":
        layers.append(nn.LayerNorm(cfg.hidden))
    elif cfg.norm == "batch":
        layers.append(nn.BatchNorm1d(cfg.hidden))
    layers.append(nn.Tanh() if cfg.activation == "tanh" else nn.GELU())
    return layers


LOG_SIGMA_RANGE = (math.log(1e-3), math.log(20.0))
"""Bounds of the translation's log sigma (metres)."""
INITIAL_SIGMA = 0.2
"""Metres: the translation sigma at initialisation."""


class VOHead(nn.Module):
    def __init__(self, cfg: HeadConfig, in_features: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Flatten(1), *_hidden(cfg, in_features), *_hidden(cfg, cfg.hidden))
        self.pose = nn.Linear(cfg.hidden, 6)
        self.fisher = nn.Linear(cfg.hidden, 9)
        self.log_sigma = nn.Linear(cfg.hidden, 1) if cfg.translation_sigma else None
        if self.log_sigma is not None:  # start at a typical error of a driving step
            nn.init.normal_(self.log_sigma.weight, std=0.01)
            nn.init.constant_(self.log_sigma.bias, math.log(INITIAL_SIGMA))
        # Small initial A: the uncertainty loss starts near the uniform distribution.
        nn.init.normal_(self.fisher.weight, std=cfg.fisher_init_std)
        nn.init.zeros_(self.fisher.bias)
        self.standardize = cfg.standardize
        if cfg.standardize:  # start at the mean step: the raw output is ~0 at init
            nn.init.normal_(self.pose.weight, std=0.01)
            nn.init.zeros_(self.pose.bias)
        self.register_buffer("pose_mean", torch.zeros(6))
        self.register_buffer("pose_std", torch.ones(6))

    def set_pose_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Mean and std (6,) of the training labels (translation m, Euler in the model's unit)."""
        self.pose_mean.copy_(torch.as_tensor(mean, dtype=self.pose_mean.dtype))
        self.pose_std.copy_(torch.as_tensor(std, dtype=self.pose_std.dtype).clamp_min(1e-6))

    @float32_block  # under autocast too: the last layers set the outputs' precision, at no cost
    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(B, N, D) tokens or (B, F) features -> pose (B, 6) = (tx, ty, tz, ex, ey, ez), A (B, 3, 3)
        and log sigma (B,) of the translation (None without ``translation_sigma``)."""
        h = self.mlp(features)
        log_sigma = None
        if self.log_sigma is not None:  # bounded: sigma in [1 mm, 20 m], no overflow in exp(-2 log sigma)
            log_sigma = self.log_sigma(h)[:, 0].clamp(LOG_SIGMA_RANGE[0], LOG_SIGMA_RANGE[1])
        return self.pose_mean + self.pose_std * self.pose(h), self.fisher(h).view(-1, 3, 3), log_sigma


__all__ = ["VOHead"]
