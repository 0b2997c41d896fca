"""The three labeller interfaces (:mod:`.labellers` lists the labellers; :mod:`.vision` and
:mod:`.glpdepth` implement the model ones), batch-first on uint8 RGB frames at their own
resolution (H, W):

- :class:`FlowLabeller` ``flow(im1, im2)``: (B, H, W, 3) x 2 -> forward flow (B, H, W, 2) in
  pixels (u right, v down) and its validity (B, H, W);
- :class:`SegLabeller` ``masks(frames)``: (B, H, W, 3) -> layout class ids (B, H, W) uint8
  (0 background, 1 vehicle, 2 pedestrian: :mod:`xvo.layout`);
- :class:`DepthLabeller` ``depth(frames)``: (B, H, W, 3) -> depth in metres (B, H, W) and
  its validity (B, H, W).

Every labeller says what it is (:meth:`Labeller.record`: name, weights file, its SHA-256), which
the driver (:mod:`.dense`) writes into the sequence's meta and compares on a rerun.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np


@dataclass
class Labeller:
    """What every labeller has: its task, its name and its weights file (None: no weights)."""

    task: ClassVar[str] = ""
    name: str = ""
    weights: Path | None = None
    _sha: str | None = field(default=None, init=False, repr=False)

    def record(self) -> dict[str, Any]:
        """``{"labeller", "weights", "weights_sha256"}``: what identifies the labels it writes."""
        from .weights import file_sha256

        if self.weights is not None and self._sha is None:
            self._sha = file_sha256(self.weights)
        return {"labeller": self.name, "weights": None if self.weights is None else str(self.weights),
                "weights_sha256": self._sha}


class FlowLabeller(Labeller):
    task: ClassVar[str] = "flow"

    def flow(self, im1: np.ndarray, im2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, H, W, 3) uint8 frame pairs -> flow (B, H, W, 2) float32 pixels, valid (B, H, W) bool."""
        raise NotImplementedError


class SegLabeller(Labeller):
    task: ClassVar[str] = "seg"

    def masks(self, frames: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8 frames -> (B, H, W) uint8 layout class ids."""
        raise NotImplementedError


class DepthLabeller(Labeller):
    task: ClassVar[str] = "depth"

    def depth(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, H, W, 3) uint8 frames -> depth (B, H, W) float32 metres, valid (B, H, W) bool."""
        raise NotImplementedError


def inside_valid(flow: np.ndarray) -> np.ndarray:
    """(..., H, W, 2) flow -> (..., H, W) bool: finite and landing inside the second frame."""
    H, W = flow.shape[-3:-1]
    x = np.arange(W, dtype=np.float32)[None, :] + flow[..., 0]
    y = np.arange(H, dtype=np.float32)[:, None] + flow[..., 1]
    return np.isfinite(flow).all(-1) & (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)


__all__ = ["DepthLabeller", "FlowLabeller", "Labeller", "SegLabeller", "inside_valid"]
