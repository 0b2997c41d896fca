"""Training: teacher and student loops (:mod:`.trainer`), pseudo-labelling and filtering (:mod:`.label`)."""

from .config import OptimConfig, SplitConfig, TrainConfig

__all__ = ["OptimConfig", "SplitConfig", "TrainConfig"]
