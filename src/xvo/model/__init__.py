"""The XVO network (``XVO``), its configuration (``model_config``) and losses (``xvo_loss``)."""

from .config import AUX_TASKS, LossConfig, ModelConfig, model_config
from .xvo import XVO, PairPrediction, XVOOutput, mirror_average

__all__ = ["AUX_TASKS", "LossConfig", "ModelConfig", "PairPrediction", "XVO", "XVOOutput", "mirror_average", "model_config"]


def __getattr__(name: str):
    # Losses and checkpoints import lazily (they pull in xvo.fisher / safetensors).
    if name == "xvo_loss":
        from . import losses

        return getattr(losses, name)
    if name in ("average_checkpoints", "save_model", "load_weights"):
        from . import checkpoint

        return getattr(checkpoint, name)
    raise AttributeError(name)
