"""The learning benchmark's peer: a plain CNN on the stacked frame pair (no flow, no tokens).

Four stride-2 stages of two 3x3 conv + BatchNorm + ReLU blocks (``cnn_channels``, by default
32 -> 256), adaptive average pooling to 3 x 5, then the same :class:`~xvo.model.heads.VOHead`
as XVO (pose + matrix Fisher). It is what a new model has to beat: if XVO, with its flow encoder, is no better than
this at the same budget, the flow encoder is not earning its cost.

>>> import torch
>>> from xvo.model import XVO, model_config
>>> net = XVO(model_config("plain-cnn")).eval()
>>> type(net).__name__, tuple(net(torch.rand(2, 6, 96, 160)).pose.shape)
('PlainCNN', (2, 6))
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import ModelConfig
from .heads import VOHead
from .xvo import XVO

POOL = (3, 5)


def _block(cin: int, cout: int, stride: int) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class PlainCNN(XVO):
    def __init__(self, config: ModelConfig):
        nn.Module.__init__(self)
        config.validate()
        self.config = config
        layers, c = [], 6
        for ch in config.cnn_channels:
            layers += _block(c, ch, 2) + _block(ch, ch, 1)
            c = ch
        self.body = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(POOL), nn.Flatten(1))
        for m in self.body.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
        self.head = VOHead(config.head, c * POOL[0] * POOL[1])
        self.decoders = nn.ModuleDict()

    def features(self, pair: torch.Tensor) -> torch.Tensor:
        """(B, 6, H, W) in [0, 1] -> (B, 3840) pooled features (centred input)."""
        return self.body(pair - 0.5)

    def parameter_counts(self) -> dict[str, int]:
        def n(m: nn.Module) -> int:
            return sum(p.numel() for p in m.parameters())

        return {"body": n(self.body), "head": n(self.head), "teacher": n(self), "total": n(self)}


__all__ = ["PlainCNN"]
