"""Typed training configuration (one YAML per experiment under ``configs/``).

>>> cfg = TrainConfig(data=[SplitConfig(root="data/kitti", seqs=["00", "02"])])
>>> cfg.optim.name, cfg.batch_size, cfg.model
('sgd', 6, 'small')
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ..config import check_range
from ..data.augment import AugmentConfig
from ..errors import InputError


@dataclass
class SplitConfig:
    """Sequences of one dataset root in the common layout."""

    root: str = ""
    seqs: list[str] | None = None
    """Sequence names (default: every sequence under ``root/sequences``)."""
    stride: int = 1
    """Frame gap of a pair."""
    pseudo: bool = True
    """Use kept pseudo-labels of ``root/pseudo/`` where the sequence has no ground truth."""

    def __post_init__(self) -> None:
        check_range("data.stride", self.stride, 1, 10_000)


@dataclass
class OptimConfig:
    name: Literal["sgd", "adamw"] = "sgd"
    lr: float = 1e-3
    momentum: float = 0.9
    nesterov: bool = True
    weight_decay: float = 0.0
    lr_decay: float = 0.99
    """Multiplicative learning-rate decay per epoch (the paper: 0.99; ``schedule: step``)."""
    schedule: Literal["step", "cosine"] = "step"
    """``step``: lr x lr_decay^epoch (the paper); ``cosine``: from lr to 0 over the run's steps
    (or its time budget), after the warm-up."""
    warmup_steps: int = 0
    grad_clip: float = 10.0
    """Clip the global gradient norm (0: off)."""
    encoder_lr_scale: float = 1.0
    """Learning-rate factor of the flow encoder (e.g. 0.3 to keep flow-pretrained features)."""

    def __post_init__(self) -> None:
        check_range("optim.lr", self.lr, 0.0, 10.0, low_open=True)
        check_range("optim.momentum", self.momentum, 0.0, 1.0)
        check_range("optim.weight_decay", self.weight_decay, 0.0, 10.0)
        check_range("optim.lr_decay", self.lr_decay, 0.0, 1.0, low_open=True)
        check_range("optim.warmup_steps", self.warmup_steps, 0, 10**9)
        check_range("optim.grad_clip", self.grad_clip, 0.0, 1e9)
        check_range("optim.encoder_lr_scale", self.encoder_lr_scale, 0.0, 100.0)


@dataclass
class TrainConfig:
    name: str = "xvo"
    out: str = ""
    """Run folder (default ``runs/<name>``): checkpoints, logs, resolved config."""
    model: str = "small"
    """Model preset (``paper``, ``small``) or a model YAML file."""
    aux: list[str] = field(default_factory=list)
    """Auxiliary tasks of the student (``audio``, ``seg``, ``flow``, ``depth``); empty: teacher."""
    model_overrides: list[str] = field(default_factory=list)
    freeze: list[str] = field(default_factory=list)
    """Parameter-name prefixes kept fixed, e.g. ``[encoder.stage1]``: a flow-pretrained first
    stage keeps its features and its backward pass is skipped (about 40 % of a ``small`` step)."""
    init: str | None = None
    """Checkpoint to start from (e.g. the teacher for a student); decoders it lacks start fresh."""
    init_encoder: str | None = None
    """Flow-encoder weights to start from: a file written by ``xvo pretrain-encoder``, or
    ``builtin`` for the flow-pretrained ``small`` encoder shipped with xvo (the role MaskFlownet's
    weights play for the paper's model). Ignored when ``init`` or a resume loads the encoder."""
    data: list[SplitConfig] = field(default_factory=list)
    val: list[SplitConfig] = field(default_factory=list)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """The paper's augmentation (docs/method.md): crop probability 0.7, k ~ U(0.7, 1); optional
    mirrored flips."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    epochs: int = 15
    max_steps: int | None = None
    """Stop after this many optimiser steps in all (for quick runs)."""
    time_budget_s: float | None = None
    """Stop after this many seconds of training (this process's; resumed runs add up)."""
    speed_balance: float = 0.0
    """Sample the training pairs so that their step lengths are more even: a pair in a 0.1 m bin of
    step length (the last bin: 1.5 m and more) that holds n pairs is drawn with weight n^-x
    (0: every pair once an epoch, as without it; 1: every bin alike). Driving data is mostly
    cruising; a creeping car (0.05-0.3 m a step at 10 Hz) is rare, and a network unsure of a
    step reads it towards the common speed (:func:`xvo.data.dataset.speed_balance_weights`)."""
    exact_flow_prob: float = 0.0
    """Networks on optical flow (``cnn.input: flow``): the probability that a training pair's input
    is the synthetic world's exact flow (the sequence's flow labels) instead of DIS's estimate. On
    the world's flat-coloured surfaces DIS reads about 0.6-0.9 of the true motion, on real texture
    nearly all of it; a network fitted to DIS's synthetic flow alone reads real motion too long."""
    exact_flow_use: str = "replace"
    """What a pair drawn by ``exact_flow_prob`` reads: ``replace``, the exact flow instead of DIS's;
    ``rescale``, DIS's flow divided by the share of the exact motion DIS read in that pair (its
    holes, noise and texture dependence kept, its gain made right: the input looks like DIS's on
    real frames, where it reads nearly all of the motion); ``replace-rescale``, the drawn pairs
    read the exact flow and every other pair with an exact flow DIS's rescaled, so that no pair
    reads DIS at its synthetic gain (a network that learns to recognise DIS's look and to make up
    for its shortfall reads real DIS, which has none, too far)."""
    dis_gain_by_row: bool = False
    """With ``exact_flow_use`` rescale or replace-rescale: DIS's flow gets a gain per row (the median
    of six horizontal bands, :func:`xvo.model.peer.rescale_to_exact`) instead of one per pair. DIS
    reads the near road's large motion shorter than the rest of the frame (on the synthetic
    worlds the lower half 0.71-0.88 of it against 0.88-0.94 over the frame), so one gain per pair
    leaves the road short, and a network that takes its speed from the road then reads real
    roads, which DIS reads in full, too far."""
    flow_depth_jitter: float = 1.0
    """Networks on optical flow: the flow's translation part above the horizon is multiplied, per
    training pair, by k with log k uniform in [-log x, log x] (1: off). That is the same drive past
    trees and facades 1/k as far away, with the same label, so the network cannot take the speed
    from how near the upper scene stands, which differs between streets and between the
    synthetic world and real towns (:mod:`xvo.train.flow_jitter`). Needs calib.txt and poses."""
    unc_start_step: int = 0
    """Switch the matrix-Fisher term on at this step (let the pose fit first)."""
    collapse_threshold: float = 0.05
    """Warn when the predictions' spread over a batch falls below this fraction of the labels'."""
    collapse_start_step: int | None = None
    """First step the collapse check counts (default: a fifth of the run, between 100 and 1000)."""
    max_bad_steps: int = 20
    """Non-finite losses or gradients skip the step; this many in a row stop the run."""
    batch_size: int = 6
    """Per process; with torchrun the global batch is batch_size x world size."""
    workers: int = 2
    seed: int = 0
    device: str = "auto"
    precision: Literal["auto", "float32", "bf16", "fp16"] = "auto"
    """Autocast precision of the network while training (the losses and the head stay float32).
    ``auto``: bf16 where the hardware computes it natively (a CPU with AVX512-BF16 or AMX, a GPU
    of compute capability >= 8), float32 elsewhere (:func:`xvo.model.runtime.train_precision`).
    ``fp16``: CUDA only, with a gradient scaler."""
    channels_last: Literal["auto", "on", "off"] = "auto"
    """Memory layout of the convolutions' weights and inputs while training (the same values,
    another order in memory). ``auto``: channels-last on the CPU, where oneDNN runs it faster
    (steps 1.25x for ``small``, 1.10x for the plain CNN: docs/benchmarks.md); the default
    layout on GPUs (not measured)."""
    log_every: int = 20
    ckpt_every: int = 500
    """Also checkpoint every this many steps (0: only at epoch ends), so a killed run loses little."""
    keep_every_s: float = 0.0
    """Also keep ``step_NNNNNN.safetensors`` every this many seconds of training (0: none), with
    ``trained_s`` in its sidecar: learning curves against time."""
    val_every: int = 1
    """Validate every this many epochs (when ``val`` is set)."""
    resume: bool | Literal["force"] = True
    """Continue from ``out/last/`` when it exists. A resume whose settings differ from the
    checkpoint's in what changes the run (anything but the keys of
    :data:`xvo.train.resume.RESUME_MAY_DIFFER`) is refused, listing the keys; ``force``
    continues anyway with the new settings; ``false`` starts over."""

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise InputError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.epochs < 1:
            raise InputError(f"epochs must be >= 1, got {self.epochs}")
        check_range("max_steps", self.max_steps, 1, 10**12, optional=True)
        check_range("time_budget_s", self.time_budget_s, 0.0, 1e9, low_open=True, optional=True)
        for name in ("log_every", "val_every", "max_bad_steps"):
            check_range(name, getattr(self, name), 1, 10**12)
        check_range("ckpt_every", self.ckpt_every, 0, 10**12)
        check_range("keep_every_s", self.keep_every_s, 0.0, 1e9)
        check_range("unc_start_step", self.unc_start_step, 0, 10**12)
        check_range("collapse_start_step", self.collapse_start_step, 0, 10**12, optional=True)
        check_range("collapse_threshold", self.collapse_threshold, 0.0, 1.0)
        check_range("seed", self.seed, 0, 2**32 - 1)
        check_range("workers", self.workers, 0, 1024)
        if not 0.0 <= self.exact_flow_prob <= 1.0:
            raise InputError(f"exact_flow_prob must lie in [0, 1], got {self.exact_flow_prob}")
        if self.exact_flow_use not in ("replace", "rescale", "replace-rescale"):
            raise InputError(f"exact_flow_use must be replace, rescale or replace-rescale, got {self.exact_flow_use!r}")
        if self.dis_gain_by_row and (self.exact_flow_prob <= 0 or self.exact_flow_use == "replace"):
            raise InputError("dis_gain_by_row rescales DIS's flow: it needs exact_flow_prob > 0 and "
                             "exact_flow_use rescale or replace-rescale")
        check_range("flow_depth_jitter", self.flow_depth_jitter, 1.0, 10.0)
        if not 0.0 <= self.speed_balance <= 1.0:
            raise InputError(f"speed_balance must lie in [0, 1], got {self.speed_balance}")

    @property
    def run_dir(self) -> str:
        return self.out or f"runs/{self.name}"


@dataclass
class PretrainConfig:
    """``xvo pretrain-encoder``'s settings (see :mod:`xvo.train.pretrain`)."""

    preset: str = "small"
    """Model preset whose encoder is trained."""
    out: str = "small-flow-encoder.safetensors"
    data: str = "out/pretrain-data"
    """Dataset root of the rendered flow data (rendered there when missing; reused)."""
    sequences_per_preset: int = 48
    frames: int = 24
    steps: int = 600
    batch_size: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    seed: int = 0
    workers: int = 2
    time_budget_s: float | None = None
    coarse_weight: float = 1.0
    """Weight of the coarse levels' EPE (1/64 ... 1/8, the mean over levels) in the loss."""

    def __post_init__(self) -> None:
        check_range("sequences_per_preset", self.sequences_per_preset, 1, 10**6)
        check_range("frames", self.frames, 2, 10**6)
        check_range("steps", self.steps, 1, 10**12)
        check_range("batch_size", self.batch_size, 1, 65536)
        check_range("lr", self.lr, 0.0, 10.0, low_open=True)
        check_range("weight_decay", self.weight_decay, 0.0, 10.0)
        check_range("seed", self.seed, 0, 2**63 - 1)
        check_range("workers", self.workers, 0, 1024)
        check_range("time_budget_s", self.time_budget_s, 0.0, 1e9, low_open=True, optional=True)
        check_range("coarse_weight", self.coarse_weight, 0.0, 1e6)


SHIPPED_CONFIGS = Path(__file__).resolve().parents[1] / "configs"
"""The experiments shipped with xvo (``xvo/configs``: in a checkout, a link to the repository's ``configs/``)."""


def experiment_path(name: str | Path) -> Path:
    """The YAML file of ``xvo train --config NAME``: ``name`` itself when it is a file or a path,
    else the shipped experiment of that name (``teacher_kitti`` -> ``xvo/configs/teacher_kitti.yaml``).

    >>> experiment_path("teacher_kitti").name
    'teacher_kitti.yaml'
    >>> experiment_path("runs/x/config.yaml").as_posix()
    'runs/x/config.yaml'
    """
    path = Path(name)
    if path.is_file() or path.suffix in (".yaml", ".yml") or len(path.parts) != 1:
        return path  # a path: a missing one is reported by the reader, naming it
    shipped = SHIPPED_CONFIGS / f"{path}.yaml"
    if shipped.is_file():
        return shipped
    names = sorted(p.stem for p in SHIPPED_CONFIGS.glob("*.yaml"))
    raise InputError(f"no such config file, nor a shipped config of that name (shipped: {', '.join(names)})", path)
