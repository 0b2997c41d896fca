"""Data: pair datasets over the common layout, augmentation, audio windows, video ingest and
dataset converters (KITTI, nuScenes, Argoverse 2). See docs/data.md."""

from .audio import DEFAULT_AUDIO_LEN, AudioTrack, fit_length
from .augment import AugmentConfig, Window, sample_window, warp_flow, warp_image, warp_nearest
from .dataset import ConcatPairs, PairSampler, SequenceDataset, make_dataset, make_loader
from .pseudo import PseudoLabels, read_pseudo_labels, write_pseudo_labels

__all__ = [
    "DEFAULT_AUDIO_LEN", "AudioTrack", "fit_length", "AugmentConfig", "Window", "sample_window", "warp_flow",
    "warp_image", "warp_nearest", "ConcatPairs", "PairSampler", "SequenceDataset", "make_dataset", "make_loader",
    "PseudoLabels", "read_pseudo_labels", "write_pseudo_labels",
]
