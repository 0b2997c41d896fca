"""The pose networks (``XVO``, the ``PlainCNN`` peer; built by ``build_model``, loaded by
``load_model``), their configuration (``model_config``) and losses (``xvo_loss``)."""

from .config import AUX_TASKS, LossConfig, ModelConfig, model_config
from .network import PairPrediction, PoseNetwork, XVOOutput, build_model, load_model, mirror_average
from .peer import PlainCNN
from .xvo import XVO

__all__ = ["AUX_TASKS", "LossConfig", "ModelConfig", "PairPrediction", "PlainCNN", "PoseNetwork", "XVO", "XVOOutput",
           "build_model", "load_model", "mirror_average", "model_config"]


def __getattr__(name: str):
    # Losses and checkpoints import lazily (they pull in xvo.fisher / safetensors).
    if name == "xvo_loss":
        from . import losses

        return getattr(losses, name)
    if name in ("average_checkpoints", "save_model", "load_weights"):
        from . import checkpoint

        return getattr(checkpoint, name)
    raise AttributeError(name)
