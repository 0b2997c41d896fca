"""VO head: flattened tokens -> FC -> tanh -> FC -> tanh -> 6 pose numbers and 9 matrix-Fisher parameters."""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import HeadConfig


class VOHead(nn.Module):
    def __init__(self, cfg: HeadConfig, in_features: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Flatten(1),
            nn.Linear(in_features, cfg.hidden),
            nn.Tanh(),
            nn.Linear(cfg.hidden, cfg.hidden),
            nn.Tanh(),
        )
        self.pose = nn.Linear(cfg.hidden, 6)
        self.fisher = nn.Linear(cfg.hidden, 9)
        # Small initial A: the uncertainty loss starts near the uniform distribution.
        nn.init.normal_(self.fisher.weight, std=cfg.fisher_init_std)
        nn.init.zeros_(self.fisher.bias)

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, D) -> pose (B, 6) = (tx, ty, tz, ex, ey, ez), A (B, 3, 3) row-major."""
        h = self.mlp(tokens)
        return self.pose(h), self.fisher(h).view(-1, 3, 3)


__all__ = ["VOHead"]
