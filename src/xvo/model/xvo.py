"""The XVO network: flow encoder -> tokens -> VO head (+ auxiliary decoders); the interface it
shares with the peer (inference, checkpoints) is :class:`xvo.model.network.PoseNetwork`.

>>> import torch
>>> from xvo.model import XVO, model_config
>>> net = XVO(model_config("small", aux=["seg"])).eval()
>>> out = net(torch.rand(2, 6, 96, 160))
>>> out.translation.shape, out.euler.shape, out.fisher.shape, out.seg.shape
(torch.Size([2, 3]), torch.Size([2, 3]), torch.Size([2, 3, 3]), torch.Size([2, 2, 24, 40]))
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import ModelConfig
from .decoders import AudioDecoder, DenseDecoder
from .encoder import FlowEncoder, PairStem
from .heads import VOHead
from .network import PoseNetwork, XVOOutput, parameter_count
from .transformer import ConvTokenEncoder, Maps, TokenEncoder


class XVO(PoseNetwork, architecture="xvo"):
    """Two-frame pose network (docs/method.md, "The network"); ``config.aux`` adds the decoders."""

    def __init__(self, config: ModelConfig):
        super().__init__(config)
        grid = config.token_grid
        self.encoder = FlowEncoder(config.encoder)
        self.pair_stem = PairStem(config.pair_stem) if config.pair_stem else None
        channels = self.encoder.out_channels + (self.pair_stem.out_channels if self.pair_stem else 0)
        if config.transformer.kind == "conv":
            self.transformer = ConvTokenEncoder(config.transformer, channels, grid)
        else:
            self.transformer = TokenEncoder(config.transformer, channels, grid)
        width, n_tokens = config.transformer.width, grid[0] * grid[1]
        self.head = VOHead(config.head, n_tokens * width)
        self.decoders = nn.ModuleDict()
        for task in config.aux:
            if task == "audio":
                self.decoders[task] = AudioDecoder(config.audio, width, n_tokens)
            else:
                self.decoders[task] = DenseDecoder(config.dense, width, grid, config.dense_out_size, 2,
                                                   sigmoid=task == "seg")

    def features(self, pair: torch.Tensor) -> torch.Tensor:
        """(B, 6, H, W) -> (B, N, D) tokens: what the head and the decoders read."""
        return self.transformer(self._with_stem(self.encoder(pair), pair))

    def _with_stem(self, encoder_map: torch.Tensor, pair: torch.Tensor | None) -> Maps:
        """The encoder map, and the early-fusion branch's map when there is one: the token
        encoder reads them as their concatenation on channels (without making it)."""
        return encoder_map if self.pair_stem is None else (encoder_map, self.pair_stem(pair))

    @property
    def flow_encoder(self) -> nn.Module:
        return self.encoder

    # ------------------------------------------------------------------ per-frame features
    @property
    def reuses_frame_features(self) -> bool:
        """A frame sequence computes each frame's stage-1 pyramid once (:meth:`frame_pyramid` +
        :meth:`forward_pyramids`), unless a subclass reads the pair another way."""
        return type(self).features is XVO.features

    def frame_pyramid(self, frames: torch.Tensor) -> list[torch.Tensor]:
        """(F, 3, H, W) frames in [0, 1] at ``config.input_size`` -> their stage-1 feature pyramids
        (six tensors, level 1 (F, c1, H/2, W/2) ... level 6 (F, c6, H/64, W/64))."""
        h, w = self.config.input_size
        if frames.dim() != 4 or frames.shape[1] != 3 or tuple(frames.shape[-2:]) != (h, w):
            raise ValueError(f"XVO.frame_pyramid: expected frames (F, 3, {h}, {w}), got {tuple(frames.shape)}")
        return self.encoder.frame_pyramid(frames)

    def forward_pyramids(self, im1: torch.Tensor, im2: torch.Tensor, p1: list[torch.Tensor], p2: list[torch.Tensor],
                         aux: bool = True) -> XVOOutput:
        """:meth:`forward` of the pairs (im1[b], im2[b]), each (B, 3, H, W), from their
        :meth:`frame_pyramid` outputs: equal to ``self(torch.cat((im1, im2), 1))``."""
        m = self.encoder.forward_pyramids(im1, im2, p1, p2)
        pair = torch.cat((im1, im2), 1) if self.pair_stem is not None else None
        return self._outputs(self.transformer(self._with_stem(m, pair)), aux)

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per part: encoder, transformer, head, each decoder, teacher, total."""
        n = parameter_count
        counts = {"encoder": n(self.encoder), "encoder.stage1": n(self.encoder.stage1),
                  "encoder.stage2": n(self.encoder.stage2) if self.encoder.stages == 2 else 0,
                  "pair_stem": n(self.pair_stem) if self.pair_stem is not None else 0,
                  "transformer": n(self.transformer), "head": n(self.head)}
        counts["teacher"] = counts["encoder"] + counts["pair_stem"] + counts["transformer"] + counts["head"]
        for task, dec in self.decoders.items():
            counts[f"decoder.{task}"] = n(dec)
        counts["total"] = n(self)
        return counts


__all__ = ["XVO"]
