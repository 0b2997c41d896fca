"""From a dataset batch (:mod:`xvo.data.dataset` keys) to loss targets (:mod:`xvo.model.losses` keys).

The two modules name things after what they hold (a dataset holds class-id masks and
pseudo-labels beside ground truth); the loss wants one pose label per pair and binary
dynamic-object maps. This is the one place that translates.

Pose label of a pair: the ground truth where the sequence has it, else the kept
pseudo-label (student training on unlabelled video), else none (``pose_valid`` False).
"""

from __future__ import annotations

from typing import Any

import torch

from ..layout import MASK_PEDESTRIAN, MASK_UNKNOWN, MASK_VEHICLE


def loss_targets(batch: dict[str, Any], device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """Batch of dataset items -> the ``batch`` mapping of :func:`xvo.model.losses.xvo_loss`.

    Shapes: translation, euler (B, 3); pose_valid, translation_valid (B,); audio (B, 2, L); seg, flow, depth
    (B, 2, h, w) with per-pixel validity of the same shape."""

    def get(key: str) -> torch.Tensor:
        return batch[key].to(device, non_blocking=True)

    out: dict[str, torch.Tensor] = {}
    gt_ok = get("pose_valid").bool()
    t, e = get("translation"), get("euler")
    if "pseudo_valid" in batch:
        ps_ok = get("pseudo_valid").bool() & ~gt_ok
        t = torch.where(ps_ok[:, None], get("pseudo_translation"), t)
        e = torch.where(ps_ok[:, None], get("pseudo_euler"), e)
        gt_ok = gt_ok | ps_ok
    out.update(translation=t.float(), euler=e.float(), pose_valid=gt_ok)
    if "translation_valid" in batch:
        out["translation_valid"] = get("translation_valid").bool()  # the loss combines it with pose_valid

    if "audio" in batch:
        out["audio"] = get("audio").float()
        out["audio_valid"] = get("audio_valid").bool()
    if "mask" in batch:
        m = get("mask")
        out["seg"] = ((m == MASK_VEHICLE) | (m == MASK_PEDESTRIAN)).float()
        out["seg_valid"] = (m != MASK_UNKNOWN) & get("mask_valid").bool()[:, None, None, None]
    if "flow" in batch:
        out["flow"] = get("flow").float()
        out["flow_valid"] = (get("flow_mask").bool()[:, None] & get("flow_valid").bool()[:, None, None, None]).expand_as(out["flow"])
    if "depth" in batch:
        out["depth"] = get("depth").float()
        out["depth_valid"] = get("depth_mask").bool() & get("depth_valid").bool()[:, None, None, None]
    return out


def model_input(batch: dict[str, Any], device: torch.device | str = "cpu") -> torch.Tensor:
    """(B, 6, H, W) float in [0, 1]: both frames on channels, as :class:`xvo.model.XVO` takes them.

    uint8 frames (a quarter of the bytes through the loader's queues) become float on the device."""
    x = torch.cat((batch["img1"], batch["img2"]), 1).to(device, non_blocking=True)
    return x.float().div_(255.0) if x.dtype == torch.uint8 else x
