"""Training: teacher and student loops (:mod:`.trainer`), pseudo-labelling and filtering (:mod:`.label`)."""

from .config import AugmentSettings, OptimConfig, SplitConfig, TrainConfig

__all__ = ["AugmentSettings", "OptimConfig", "SplitConfig", "TrainConfig"]
