"""The auxiliary labellers: pretrained models that give unlabelled video the student's dense
labels (docs/training.md, "Auxiliary pseudo-labels").

The three interfaces (flow, seg, depth) are in :mod:`.base`; the driver (:mod:`.dense`) brings
the outputs to the label size and writes them. Labellers:

==========  ==============  =====================================================  ===========
task        name            model                                                  needs
==========  ==============  =====================================================  ===========
flow        ``dis``         OpenCV's DIS optical flow (medium preset; default)     OpenCV
flow        ``raft``        torchvision's RAFT (large), Sintel/KITTI weights       torchvision
flow        ``raft-small``  torchvision's RAFT (small)                             torchvision
seg         ``maskrcnn``    torchvision's Mask R-CNN (ResNet-50 FPN), COCO         torchvision
depth       ``glpdepth``    GLPDepth (MiT-b4 + its decoder), NYU weights           weights
==========  ==============  =====================================================  ===========

Every labeller says what it is (:meth:`Labeller.record`: name, weights file, its SHA-256), which
the driver writes into the sequence's meta and compares on a rerun.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import InputError
from .base import FlowLabeller, Labeller, inside_valid

FLOW_LABELLERS = ("dis", "raft", "raft-small")
SEG_LABELLERS = ("maskrcnn",)
DEPTH_LABELLERS = ("glpdepth",)
DEFAULTS = {"flow": "dis", "seg": "maskrcnn", "depth": "glpdepth"}
CHOICES = {"flow": FLOW_LABELLERS, "seg": SEG_LABELLERS, "depth": DEPTH_LABELLERS}


@dataclass
class DISFlow(FlowLabeller):
    """OpenCV's DIS optical flow on the grey frames: no weights, a few tens of ms a frame on a
    CPU. ``preset``: ``ultrafast``, ``fast`` or ``medium`` (OpenCV's presets)."""

    name: str = "dis"
    preset: str = "medium"

    def __post_init__(self) -> None:
        from ...model.dis import dis_instance

        dis_instance(self.preset)  # an unknown preset fails here, naming the known ones

    def record(self) -> dict[str, Any]:
        return {**super().record(), "preset": self.preset}

    def flow(self, im1: np.ndarray, im2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from ...model.dis import dis_flow, rgb_to_grey

        out = dis_flow(rgb_to_grey(im1), rgb_to_grey(im2), self.preset)
        return out, inside_valid(out)


def make_labeller(task: str, name: str | None = None, weights: str | Path | None = None, device: str = "cpu",
                  download: bool = False) -> Labeller:
    """The labeller ``name`` (default :data:`DEFAULTS`) of ``task`` (``flow``, ``seg``, ``depth``)
    on ``device``, its weights from ``weights`` or the cache (:func:`.weights.find_weights`)."""
    if task not in CHOICES:
        raise InputError(f"unknown auxiliary task {task!r}; choose from {sorted(CHOICES)}")
    name = name or DEFAULTS[task]
    if name not in CHOICES[task]:
        raise InputError(f"unknown {task} labeller {name!r}; choose from {list(CHOICES[task])}")
    if name == "dis":
        if weights is not None:
            raise InputError("the dis flow labeller has no weights (drop --weights for flow)")
        return DISFlow()
    if name in ("raft", "raft-small"):
        from .vision import RAFTFlow

        return RAFTFlow.load(small=name == "raft-small", weights=weights, device=device, download=download)
    if name == "maskrcnn":
        from .vision import MaskRCNNSeg

        return MaskRCNNSeg.load(weights=weights, device=device, download=download)
    from .glpdepth import GLPDepthLabeller

    return GLPDepthLabeller.load(weights=weights, device=device)
