"""What a training run is built from, before its loop starts: the model (and its initial
weights), the dataset of its splits, the optimiser and its learning-rate schedule, the frozen
parameters, the pose statistics of a standardised head, and the logger (log.jsonl and
TensorBoard). :mod:`.trainer` assembles them."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ..errors import InputError
from .config import SplitConfig, TrainConfig

if TYPE_CHECKING:
    from ..model import PoseNetwork


def model_for_run(cfg: TrainConfig) -> PoseNetwork:
    """The network a run trains: ``cfg.model`` (a preset or a model YAML) with its overrides and
    auxiliary tasks, fresh weights."""
    from ..model import build_model, model_config

    return build_model(model_config(cfg.model, aux=cfg.aux, overrides=cfg.model_overrides))


def load_init(model: PoseNetwork, path: str | Path) -> list[str]:
    """Load a checkpoint into ``model``, allowing only decoders the checkpoint lacks (a teacher
    initialising a student). Returns the names of the freshly initialised tensors."""
    from safetensors import safe_open

    from ..model.checkpoint import checkpoint_paths, load_weights

    load_weights(model, path, allow_missing=("decoders.",))
    with safe_open(str(checkpoint_paths(path)[0]), "pt") as f:
        have = set(f.keys())
    return sorted(k for k in model.state_dict() if k not in have)


def build_dataset(splits: list[SplitConfig], model_cfg, cfg: TrainConfig, train: bool):
    from ..data.dataset import ConcatPairs, SequenceDataset

    if not splits:
        raise InputError("no training data: set data (a list of {root, seqs}) in the config")
    aux = set(model_cfg.aux)
    labels = [name for name, task in (("mask", "seg"), ("flow", "flow"), ("depth", "depth")) if task in aux]
    exact_flow = train and cfg.exact_flow_prob > 0
    if exact_flow:  # the flow labels are the network's input: at its input size (it has no decoders)
        if model_cfg.cnn.input != "flow":
            raise InputError("exact_flow_prob: only a network on optical flow (model cnn.input: flow) reads flow")
        labels = ["flow"]
    jitter = train and cfg.flow_depth_jitter > 1.0
    if jitter and model_cfg.cnn.input != "flow":
        raise InputError("flow_depth_jitter: only a network on optical flow (model cnn.input: flow) reads flow")
    augment = cfg.augment if train else None
    parts = []
    for s in splits:
        if not s.root:
            raise InputError("data: every entry needs a root")
        parts.append(SequenceDataset(s.root, seqs=s.seqs, stride=s.stride, size=tuple(model_cfg.input_size),
                                     augment=augment, audio_len=model_cfg.audio.length if "audio" in aux else 0,
                                     labels=labels, pseudo=s.pseudo,
                                     label_size=tuple(model_cfg.input_size if exact_flow else model_cfg.dense_out_size),
                                     seed=cfg.seed, uint8_images=True, fit=model_cfg.input_fit,
                                     intrinsics=jitter))
    ds = parts[0] if len(parts) == 1 else ConcatPairs(parts)
    if len(ds) == 0:
        raise InputError("the training data has no frame pairs")
    return ds


def _labelled_pairs(ds) -> int:
    parts = getattr(ds, "datasets", [ds])
    n = 0
    for p in parts:
        for s in p.seqs:
            pairs = max(0, s.info.num_frames - p.stride)
            n += pairs if s.info.poses is not None else len(s.pseudo)
    return n


_TB_NOTICE_SHOWN = False


class _Logger:
    def __init__(self, run_dir: Path, enabled: bool):
        global _TB_NOTICE_SHOWN
        self.enabled = enabled
        self.path = run_dir / "log.jsonl"
        self.tb = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is optional, but say so: a silent gap looks like a bug
                if not _TB_NOTICE_SHOWN:
                    _TB_NOTICE_SHOWN = True
                    print("TensorBoard logging is off (tensorboard is not installed); to turn it on: "
                          "pip install 'xvo[tensorboard]'. log.jsonl and training.png are written anyway.",
                          flush=True)
            else:
                self.tb = SummaryWriter(str(run_dir / "tb"))

    def log(self, record: dict[str, Any], step: int) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self.tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and k not in ("step", "epoch"):
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _lr_at(cfg: TrainConfig, epoch: int, step: int, progress: float = 0.0) -> float:
    """Learning rate at ``step``; ``progress`` in [0, 1] is the fraction of the run done (cosine)."""
    o = cfg.optim
    warm = min(1.0, (step + 1) / o.warmup_steps) if o.warmup_steps > 0 else 1.0
    if o.schedule == "cosine":
        return o.lr * warm * 0.5 * (1.0 + math.cos(math.pi * min(1.0, max(0.0, progress))))
    return o.lr * (o.lr_decay**epoch) * warm


def freeze(model: torch.nn.Module, prefixes: list[str]) -> list[str]:
    """Fix the parameters whose names start with one of ``prefixes``; returns their names."""
    names = [n for n, _ in model.named_parameters()]
    unknown = [p for p in prefixes if not any(n == p or n.startswith(p + ".") for n in names)]
    if unknown:
        raise InputError(f"freeze: no parameter of the model starts with {unknown} "
                         f"(top-level modules: {sorted({n.split('.')[0] for n in names})})")
    frozen = []
    for n, p in model.named_parameters():
        if any(n == q or n.startswith(q + ".") for q in prefixes):
            p.requires_grad_(False)
            frozen.append(n)
    return frozen


def _optimizer(cfg: TrainConfig, model: PoseNetwork) -> torch.optim.Optimizer:
    """One parameter group per learning-rate factor (``lr_scale``: the flow encoder's may differ);
    frozen parameters are left out."""
    o = cfg.optim
    enc = model.flow_encoder
    enc_ids = {id(p) for p in enc.parameters()} if enc is not None else set()
    groups = [{"params": [p for p in model.parameters() if id(p) not in enc_ids and p.requires_grad],
               "lr_scale": 1.0}]
    enc_params = [p for p in enc.parameters() if p.requires_grad] if enc is not None else []
    if enc_params:
        groups.append({"params": enc_params, "lr_scale": o.encoder_lr_scale})
    if o.name == "sgd":
        return torch.optim.SGD(groups, lr=o.lr, momentum=o.momentum, nesterov=o.nesterov and o.momentum > 0,
                               weight_decay=o.weight_decay)
    return torch.optim.AdamW(groups, lr=o.lr, weight_decay=o.weight_decay)


def pose_statistics(ds) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (6,) of the pose labels (translation m, Euler deg) of every labelled pair.

    Ground truth where a sequence has it, else its kept pseudo-labels (what the loss will see)."""
    from ..geometry import invert_pose, rotation_to_euler

    rows = []
    for p in getattr(ds, "datasets", [ds]):
        for s in p.seqs:
            if s.info.poses is not None:
                T = s.info.poses
                rel = invert_pose(T[: -p.stride]) @ T[p.stride :]  # the dataset's pair labels
                rows.append(np.concatenate([rel[:, :3, 3], rotation_to_euler(rel[:, :3, :3], degrees=True)], 1))
            elif s.pseudo_labels is not None and s.pseudo:
                rows.append(s.pseudo_labels.pose[sorted(s.pseudo.values())])
    y = np.concatenate(rows) if rows else np.zeros((0, 6))
    if len(y) < 2:
        raise InputError("fewer than 2 labelled pairs: cannot standardise the pose targets")
    return y.mean(0), y.std(0)


# Floors of the label std a standardising head divides by (m, m, m, deg, deg, deg): an axis that
# hardly varies in the training data (a straight, level drive) must not blow its errors up.
STD_FLOOR = np.array([0.01, 0.01, 0.01, 0.01, 0.01, 0.01])


def _set_pose_statistics(model: PoseNetwork, ds, flip: float) -> None:
    mean, std = pose_statistics(ds)
    std = np.maximum(std, STD_FLOOR)
    if flip:  # mirrored pairs negate tx, yaw and roll: their mean tends to 0
        mean = mean.copy()
        mean[[0, 4, 5]] *= 1.0 - 2.0 * min(1.0, max(0.0, flip))
    if model.config.euler_unit == "rad":
        mean[3:], std[3:] = np.radians(mean[3:]), np.radians(std[3:])
    model.head.set_pose_statistics(torch.from_numpy(mean), torch.from_numpy(std))


def load_encoder_init(model: PoseNetwork, spec: str) -> Path:
    """Load flow-encoder weights (``builtin`` or a file of ``xvo pretrain-encoder``) into ``model``."""
    from .pretrain import builtin_encoder_path, load_encoder

    if model.flow_encoder is None:
        raise InputError(f"init_encoder: the {model.architecture} architecture has no flow encoder to "
                         "initialise; set init_encoder: null")
    path = builtin_encoder_path(model.config) if spec == "builtin" else Path(spec)
    load_encoder(model, path)
    return path
