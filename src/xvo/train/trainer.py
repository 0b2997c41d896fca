"""Training loop for teachers and students, on one device or many (torchrun).

A run folder holds everything a run needs to continue after being killed::

    <out>/config.yaml           the resolved configuration
    <out>/last.safetensors      weights (+ last.json sidecar) of the latest checkpoint
    <out>/last_state.pt         optimiser state, epoch and step (tensors and numbers only)
    <out>/model.safetensors     the final model (+ model.json)
    <out>/best.safetensors      best validation t_rel (when ``val`` is set)
    <out>/log.jsonl             one JSON line per logging step / validation
    <out>/tb/                   TensorBoard events (when tensorboard is installed)
    <out>/training.png          loss terms and validation figures against the step

Checkpoints are written atomically; rerunning the same command resumes from ``last``.
Distributed: ``torchrun --nproc-per-node N -m xvo train ...`` (one process per GPU); each
rank reads its share of every epoch's pairs, rank 0 logs and saves.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import InputError
from ..fileio import atomic_path, write_text_atomic
from .config import SplitConfig, TrainConfig
from .targets import loss_targets, model_input


@dataclass
class TrainResult:
    model_path: Path
    steps: int
    epochs: int
    last_loss: float
    first_loss: float
    val: dict[str, Any] | None = None


# --------------------------------------------------------------------------- set-up helpers


def _dist_env() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "auto":
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise InputError(f"device: unknown device {name!r} (use auto, cpu, cuda, cuda:N)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device: {name} requested but CUDA is not available")
    return dev


def build_model(cfg: TrainConfig):
    from ..model import XVO, model_config

    return XVO(model_config(cfg.model, aux=cfg.aux, overrides=cfg.model_overrides))


def load_init(model, path: str | Path) -> list[str]:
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
    augment = cfg.augment if train else None
    parts = []
    for s in splits:
        if not s.root:
            raise InputError("data: every entry needs a root")
        parts.append(SequenceDataset(s.root, seqs=s.seqs, stride=s.stride, size=tuple(model_cfg.input_size),
                                     augment=augment, audio_len=model_cfg.audio.length if "audio" in aux else 0,
                                     labels=labels, label_size=tuple(model_cfg.dense_out_size), pseudo=s.pseudo,
                                     seed=cfg.seed, uint8_images=True))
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


class _Logger:
    def __init__(self, run_dir: Path, enabled: bool):
        self.enabled = enabled
        self.path = run_dir / "log.jsonl"
        self.tb = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tb"))
            except Exception:  # tensorboard is optional
                self.tb = None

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


def _lr_at(cfg: TrainConfig, epoch: int, step: int) -> float:
    o = cfg.optim
    warm = min(1.0, (step + 1) / o.warmup_steps) if o.warmup_steps > 0 else 1.0
    return o.lr * (o.lr_decay**epoch) * warm


def _optimizer(cfg: TrainConfig, params) -> torch.optim.Optimizer:
    o = cfg.optim
    if o.name == "sgd":
        return torch.optim.SGD(params, lr=o.lr, momentum=o.momentum, nesterov=o.nesterov and o.momentum > 0,
                               weight_decay=o.weight_decay)
    return torch.optim.AdamW(params, lr=o.lr, weight_decay=o.weight_decay)


def _save(model, optim, run: Path, epoch: int, step_in_epoch: int, global_step: int, cfg: TrainConfig,
          name: str = "last", extra: dict[str, Any] | None = None) -> None:
    info = {"name": cfg.name, "epoch": epoch, "step_in_epoch": step_in_epoch, "global_step": global_step,
            "data": [dataclasses.asdict(s) for s in cfg.data], **(extra or {})}
    model.save(run / f"{name}.safetensors", training=info)
    if name == "last":
        state = {"optimizer": optim.state_dict(), "epoch": epoch, "step_in_epoch": step_in_epoch,
                 "global_step": global_step}
        with atomic_path(run / "last_state.pt") as tmp:
            torch.save(state, tmp)


# --------------------------------------------------------------------------- the loop


def train(cfg: TrainConfig, progress: bool = True) -> TrainResult:
    """Train per ``cfg``; returns where the final model is. Resumes from ``<out>/last``."""
    import yaml
    from tqdm import tqdm

    from ..data.dataset import make_loader
    from ..model.losses import xvo_loss

    world, rank, local_rank = _dist_env()
    distributed = world > 1
    if distributed:
        import torch.distributed as dist

        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    device = resolve_device(cfg.device, local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    torch.manual_seed(cfg.seed + rank)
    main = rank == 0

    run = Path(cfg.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    model = build_model(cfg)
    ds = build_dataset(cfg.data, model.config, cfg, train=True)
    if _labelled_pairs(ds) == 0:
        raise InputError("no pair of the training data has a pose label (ground-truth poses or kept pseudo-labels)")
    if main:
        write_text_atomic(run / "config.yaml", yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False))

    start_epoch, start_step, global_step = 0, 0, 0
    state_file = run / "last_state.pt"
    resumed = cfg.resume and state_file.is_file() and (run / "last.safetensors").is_file()
    if resumed:
        from ..model.checkpoint import load_weights

        load_weights(model, run / "last.safetensors")  # a changed model config is a clear error
    elif cfg.init:
        load_init(model, cfg.init)
    model.to(device)
    optim = _optimizer(cfg, model.parameters())
    if resumed:
        state = torch.load(state_file, map_location=device, weights_only=True)
        optim.load_state_dict(state["optimizer"])
        start_epoch, start_step, global_step = state["epoch"], state["step_in_epoch"], state["global_step"]

    net = model
    if distributed:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    loader = make_loader(ds, cfg.batch_size, workers=cfg.workers, shuffle=True, seed=cfg.seed,
                         num_replicas=world, rank=rank)
    steps_per_epoch = len(loader)
    if steps_per_epoch == 0:
        raise InputError(f"{len(ds)} pairs are fewer than one batch of {cfg.batch_size} per process")
    total_steps = cfg.epochs * steps_per_epoch
    if cfg.max_steps is not None:
        total_steps = min(total_steps, cfg.max_steps)

    amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(cfg.amp)
    scaler = torch.amp.GradScaler("cuda", enabled=cfg.amp == "fp16" and device.type == "cuda")
    logger = _Logger(run, main)
    model.train()
    first_loss = last_loss = math.nan
    window: dict[str, list[float]] = {}
    t_window, n_window = time.perf_counter(), 0
    bar = tqdm(total=total_steps, initial=global_step, unit="step", disable=not (progress and main), desc=cfg.name)
    val_result = None
    done = global_step >= total_steps
    epoch = start_epoch
    for epoch in range(start_epoch, cfg.epochs):
        if done:
            break
        skip = start_step if epoch == start_epoch else 0  # resuming mid-epoch: those batches were used
        loader.sampler.set_epoch(epoch, skip=skip * cfg.batch_size)
        step_in_epoch = skip - 1
        for step_in_epoch, batch in enumerate(loader, start=skip):
            lr = _lr_at(cfg, epoch, global_step)
            for g in optim.param_groups:
                g["lr"] = lr
            x = model_input(batch, device)
            targets = loss_targets(batch, device)
            ctx = torch.autocast(device.type, dtype=amp_dtype) if amp_dtype is not None else nullcontext()
            with ctx:
                out = net(x)
            terms = xvo_loss(_float_output(out), targets, model.config.loss)
            loss = terms["total"]
            if not torch.isfinite(loss):
                raise FloatingPointError(f"loss is {loss.item()} at epoch {epoch} step {step_in_epoch}; "
                                         "lower optim.lr or check the labels")
            optim.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            if cfg.optim.grad_clip > 0:
                scaler.unscale_(optim)
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
            scaler.step(optim)
            scaler.update()
            global_step += 1
            value = float(loss.detach())
            first_loss = value if math.isnan(first_loss) else first_loss
            last_loss = value
            for k, v in terms.items():
                window.setdefault(k, []).append(float(v.detach()))
            n_window += x.shape[0]
            bar.update(1)
            bar.set_postfix(loss=f"{value:.4f}", lr=f"{lr:.2e}")
            if main and (global_step % cfg.log_every == 0 or global_step == total_steps):
                dt = time.perf_counter() - t_window
                rec = {"epoch": epoch, "step": global_step, "lr": lr,
                       **{f"loss/{k}": float(np.mean(v)) for k, v in window.items()},
                       "pairs_per_s": n_window * world / max(dt, 1e-9)}
                logger.log(rec, global_step)
                window, t_window, n_window = {}, time.perf_counter(), 0
            if main and cfg.ckpt_every and global_step % cfg.ckpt_every == 0:
                _save(model, optim, run, epoch, step_in_epoch + 1, global_step, cfg)
            if global_step >= total_steps:
                done = True
                break
        epoch_finished = not done or step_in_epoch + 1 == steps_per_epoch
        if main:
            if epoch_finished:
                _save(model, optim, run, epoch + 1, 0, global_step, cfg)
            else:
                _save(model, optim, run, epoch, step_in_epoch + 1, global_step, cfg)
            if cfg.val and ((epoch + 1) % cfg.val_every == 0 or done):
                val_result = validate(model, cfg.val, run, epoch, logger, global_step)
                model.train()
        if distributed:
            torch.distributed.barrier()
    bar.close()
    logger.close()
    final = run / "model.safetensors"
    if main:
        model.save(final, training={"name": cfg.name, "global_step": global_step, "epochs": epoch + 1,
                                    "data": [dataclasses.asdict(s) for s in cfg.data],
                                    "final_loss": last_loss})
        from .plots import plot_training_log

        if logger.path.is_file():
            plot_training_log(logger.path, run / "training.png")
    if distributed:
        torch.distributed.destroy_process_group()
    return TrainResult(final, global_step, epoch + 1, last_loss, first_loss, val_result)


def _float_output(out):
    """Autocast outputs in bf16/fp16 -> float32, so the losses (matrix-Fisher) run in full precision."""
    for f in dataclasses.fields(out):
        v = getattr(out, f.name)
        if isinstance(v, torch.Tensor) and v.is_floating_point() and v.dtype != torch.float32:
            setattr(out, f.name, v.float())
    return out


@torch.no_grad()
def validate(model, splits: list[SplitConfig], run: Path, epoch: int, logger: _Logger | None = None,
             step: int = 0) -> dict[str, Any]:
    """Predict every validation sequence, evaluate it against its ground truth (no alignment)."""
    from ..eval import evaluate
    from ..infer import predict_sequence
    from ..layout import list_sequences, read_sequence

    gt, pred = {}, {}
    for s in splits:
        for seq in s.seqs or list_sequences(s.root):
            info = read_sequence(s.root, seq)
            if info.poses is None:
                continue
            key = f"{Path(s.root).name}/{seq}" if len(splits) > 1 else seq
            gt[key] = info.poses
            pred[key] = predict_sequence(model, s.root, seq).poses
    if not gt:
        raise InputError("val: no validation sequence has ground-truth poses")
    res = evaluate(gt, pred, align="none", protocol="xvo")
    mean = res["mean"]
    rec = {"epoch": epoch, "step": step, **{f"val/{k}": v for k, v in mean.items() if isinstance(v, (int, float))}}
    if logger is not None:
        logger.log(rec, step)
    best_file = run / "best_score.json"
    t_rel = mean.get("t_rel")
    score = t_rel if t_rel is not None else mean.get("ate")
    best = json.loads(best_file.read_text()) if best_file.is_file() else None
    if score is not None and (best is None or score < best["score"]):
        model.save(run / "best.safetensors", training={"epoch": epoch, "step": step, "val": mean})
        write_text_atomic(best_file, json.dumps({"score": score, "epoch": epoch, "step": step, "val": mean}, indent=2))
    return res
