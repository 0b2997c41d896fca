"""Data: pair datasets over the common layout, augmentation, audio windows, video ingest and
dataset converters (KITTI, nuScenes, Argoverse 2). See docs/data.md.

Names are imported lazily, so ``xvo ingest`` and ``xvo convert`` (and their worker processes)
do not pay for importing torch."""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "DEFAULT_AUDIO_LEN": "audio", "AudioTrack": "audio", "fit_length": "audio",
    "AugmentConfig": "augment", "CameraRotation": "augment", "Window": "augment", "photometric": "augment",
    "sample_window": "augment",
    "warp_flow": "augment", "warp_image": "augment", "warp_nearest": "augment",
    "ConcatPairs": "dataset", "PairSampler": "dataset", "SequenceDataset": "dataset", "make_dataset": "dataset",
    "make_loader": "dataset",
    "PseudoLabels": "pseudo", "read_pseudo_labels": "pseudo", "write_pseudo_labels": "pseudo",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
