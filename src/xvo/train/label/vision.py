"""The torchvision labellers: Mask R-CNN (dynamic-object masks) and RAFT (optical flow).

torchvision is an optional dependency (``pip install 'xvo[labellers]'``); importing this module
does not need it, building a labeller does (:func:`.weights.require_torchvision`). The weights
are torchvision's own (COCO for Mask R-CNN; RAFT's ``C_T_SKHT_V2`` / ``C_T_V2``), read from
``--weights FILE`` or torchvision's cache under the file name torchvision gives them, never
downloaded without ``download=True``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...layout import MASK_BACKGROUND, MASK_PEDESTRIAN, MASK_VEHICLE
from .base import FlowLabeller, SegLabeller, inside_valid
from .weights import find_weights, load_into, require_torchvision

COCO_TO_LAYOUT = {1: MASK_PEDESTRIAN, 2: MASK_VEHICLE, 3: MASK_VEHICLE, 4: MASK_VEHICLE, 6: MASK_VEHICLE,
                  8: MASK_VEHICLE}
"""torchvision's COCO category ids of the dynamic objects -> layout mask ids: person ->
pedestrian; bicycle, car, motorcycle, bus, truck -> vehicle (a rider is a person on one)."""


def _to_tensor(frames: np.ndarray, device: Any) -> Any:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float in [0, 1] on ``device``."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(frames)).to(device).permute(0, 3, 1, 2).float().div_(255.0)


@dataclass
class MaskRCNNSeg(SegLabeller):
    """Mask R-CNN (ResNet-50 FPN, COCO): instances of :data:`COCO_TO_LAYOUT` with a score of at
    least ``score`` paint their mask (probability >= 0.5) with the layout id, the most confident
    instance on top. Frames are not up-sampled: the short side is min(H, ``max_side``)."""

    name: str = "maskrcnn"
    model: Any = None
    device: Any = "cpu"
    score: float = 0.5
    max_side: int = 800

    @classmethod
    def load(cls, weights: str | Path | None = None, device: Any = "cpu", download: bool = False) -> MaskRCNNSeg:
        require_torchvision("maskrcnn")
        from torchvision.models.detection import (
            MaskRCNN_ResNet50_FPN_Weights,
            maskrcnn_resnet50_fpn,
        )

        url = MaskRCNN_ResNet50_FPN_Weights.COCO_V1.url
        path = find_weights(weights, Path(url).name, url, "Mask R-CNN (COCO)", download)
        net = maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=91)
        load_into(net, path, "torchvision Mask R-CNN ResNet-50 FPN (91 COCO classes)")
        return cls(weights=path, model=net.to(device).eval(), device=device)

    def record(self) -> dict[str, Any]:
        return {**super().record(), "score": self.score, "classes": "person, bicycle, car, motorcycle, bus, truck"}

    def masks(self, frames: np.ndarray) -> np.ndarray:
        import torch

        B, H, W = frames.shape[:3]
        self.model.transform.min_size = (min(H, W, self.max_side),)
        self.model.transform.max_size = max(H, W)
        with torch.inference_mode():
            dets = self.model(list(_to_tensor(frames, self.device)))
        out = np.full((B, H, W), MASK_BACKGROUND, np.uint8)
        for b, det in enumerate(dets):
            labels = det["labels"].cpu().numpy()
            scores = det["scores"].cpu().numpy()
            probs = det["masks"][:, 0].cpu().numpy()  # (N, H, W) in [0, 1]
            for k in np.argsort(scores):  # least confident first: the most confident ends on top
                cid = COCO_TO_LAYOUT.get(int(labels[k]))
                if cid is not None and scores[k] >= self.score:
                    out[b][probs[k] >= 0.5] = cid
        return out


@dataclass
class RAFTFlow(FlowLabeller):
    """torchvision's RAFT (large or small) with ``updates`` refinement iterations, on frames
    resized to :func:`_raft_size` (the flow resized back and its vectors rescaled)."""

    name: str = "raft"
    model: Any = None
    device: Any = "cpu"
    updates: int = 12

    @classmethod
    def load(cls, small: bool = False, weights: str | Path | None = None, device: Any = "cpu",
             download: bool = False) -> RAFTFlow:
        require_torchvision("raft-small" if small else "raft")
        from torchvision.models import optical_flow as of

        if small:
            url, build, what = of.Raft_Small_Weights.C_T_V2.url, of.raft_small, "RAFT small (C_T_V2)"
        else:
            url, build, what = of.Raft_Large_Weights.C_T_SKHT_V2.url, of.raft_large, "RAFT large (C_T_SKHT_V2)"
        path = find_weights(weights, Path(url).name, url, what, download)
        net = build(weights=None, progress=False)
        load_into(net, path, f"torchvision {what}")
        return cls(name="raft-small" if small else "raft", weights=path, model=net.to(device).eval(), device=device)

    def record(self) -> dict[str, Any]:
        return {**super().record(), "updates": self.updates}

    def flow(self, im1: np.ndarray, im2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import torch
        import torch.nn.functional as F

        H, W = im1.shape[1:3]
        h, w = _raft_size(H, W)
        a = _to_tensor(im1, self.device) * 2 - 1  # RAFT's input range [-1, 1]
        b = _to_tensor(im2, self.device) * 2 - 1
        if (h, w) != (H, W):
            a = F.interpolate(a, size=(h, w), mode="bilinear", align_corners=False)
            b = F.interpolate(b, size=(h, w), mode="bilinear", align_corners=False)
        with torch.inference_mode():
            f = self.model(a, b, num_flow_updates=self.updates)[-1]
            if (h, w) != (H, W):
                f = F.interpolate(f, size=(H, W), mode="bilinear", align_corners=False)
                f = f * torch.tensor([W / w, H / h], device=f.device).view(1, 2, 1, 1)
        flow = f.permute(0, 2, 3, 1).float().cpu().numpy()
        return flow, inside_valid(flow)


def _raft_size(H: int, W: int) -> tuple[int, int]:
    """RAFT's working size for (H, W) frames: multiples of 8, both sides at least 128 (its
    correlation pyramid needs 16 cells at 1/8), the aspect kept where a side is scaled up.

    >>> _raft_size(540, 960), _raft_size(38, 124)
    ((544, 960), (128, 424))
    """
    s = max(1.0, 128 / min(H, W))
    return max(128, -(-round(H * s) // 8) * 8), max(128, -(-round(W * s) // 8) * 8)
