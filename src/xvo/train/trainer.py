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
from .monitor import HealthMonitor
from .targets import loss_targets, model_input


@dataclass
class TrainResult:
    model_path: Path
    steps: int
    epochs: int
    last_loss: float
    first_loss: float
    val: dict[str, Any] | None = None
    health: dict[str, Any] | None = None
    """``collapse``: the figures when the predictions stopped depending on the input (or None);
    ``last``: the newest health figures."""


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


def _optimizer(cfg: TrainConfig, model: torch.nn.Module) -> torch.optim.Optimizer:
    """One parameter group per learning-rate factor (``lr_scale``: the encoder's may differ);
    frozen parameters are left out."""
    o = cfg.optim
    enc = getattr(model, "encoder", None)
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


def _set_pose_statistics(model, ds, flip: float) -> None:
    mean, std = pose_statistics(ds)
    std = np.maximum(std, STD_FLOOR)
    if flip:  # mirrored pairs negate tx, yaw and roll: their mean tends to 0
        mean = mean.copy()
        mean[[0, 4, 5]] *= 1.0 - 2.0 * min(1.0, max(0.0, flip))
    if model.config.euler_unit == "rad":
        mean[3:], std[3:] = np.radians(mean[3:]), np.radians(std[3:])
    model.head.set_pose_statistics(torch.from_numpy(mean), torch.from_numpy(std))


def load_encoder_init(model, spec: str) -> Path:
    """Load flow-encoder weights (``builtin`` or a file of ``xvo pretrain-encoder``) into ``model``."""
    from .pretrain import builtin_encoder_path, load_encoder

    path = builtin_encoder_path(model.config) if spec == "builtin" else Path(spec)
    load_encoder(model, path)
    return path


def _save(model, optim, run: Path, epoch: int, step_in_epoch: int, global_step: int, cfg: TrainConfig,
          name: str = "last", extra: dict[str, Any] | None = None, trained_s: float = 0.0) -> None:
    info = {"name": cfg.name, "epoch": epoch, "step_in_epoch": step_in_epoch, "global_step": global_step,
            "data": [dataclasses.asdict(s) for s in cfg.data], **(extra or {})}
    model.save(run / f"{name}.safetensors", training=info)
    if name == "last":
        state = {"optimizer": optim.state_dict(), "epoch": epoch, "step_in_epoch": step_in_epoch,
                 "global_step": global_step, "trained_s": float(trained_s)}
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
    if cfg.batch_size < 2 and any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules()):
        raise InputError(f"batch_size {cfg.batch_size}: model {model.config.name!r} has BatchNorm layers, "
                         "which need at least 2 pairs a batch")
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
    else:
        if cfg.init:
            load_init(model, cfg.init)
        elif cfg.init_encoder:
            load_encoder_init(model, cfg.init_encoder)
        if model.head.standardize:
            _set_pose_statistics(model, ds, cfg.augment.flip_prob)
    if cfg.freeze:
        freeze(model, cfg.freeze)
    model.to(device)
    optim = _optimizer(cfg, model)
    state: dict[str, Any] = {}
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
    start = cfg.collapse_start_step
    if start is None:  # a fifth of the run; a time-budgeted run has no known length: step 100
        start = 100 if cfg.time_budget_s is not None else max(100, min(1000, total_steps // 5))
    monitor = HealthMonitor(model, threshold=cfg.collapse_threshold, start_step=start)
    budget = cfg.time_budget_s
    trained_s = float(state.get("trained_s", 0.0)) if resumed else 0.0
    t_start = time.perf_counter() - trained_s
    bad_steps = 0
    next_keep = (math.floor(trained_s / cfg.keep_every_s) + 1) * cfg.keep_every_s if cfg.keep_every_s > 0 else math.inf
    model.train()
    first_loss = last_loss = math.nan
    window: dict[str, list[float]] = {}
    t_window, n_window = time.perf_counter(), 0
    # A time-budgeted run's step count is not known in advance: the bar counts steps and time.
    bar_total = total_steps if (budget is None or cfg.max_steps is not None) else None
    bar = tqdm(total=bar_total, initial=global_step, unit="step", disable=not (progress and main),
               desc=cfg.name if budget is None else f"{cfg.name} ({budget:.0f} s)")
    val_result = None
    warned = False
    done = global_step >= total_steps or (budget is not None and trained_s >= budget)
    epoch = start_epoch
    for epoch in range(start_epoch, cfg.epochs):
        if done:
            break
        skip = start_step if epoch == start_epoch else 0  # resuming mid-epoch: those batches were used
        loader.sampler.set_epoch(epoch, skip=skip * cfg.batch_size)
        step_in_epoch = skip - 1
        for step_in_epoch, batch in enumerate(loader, start=skip):
            elapsed = time.perf_counter() - t_start
            progress_frac = max(global_step / total_steps, elapsed / budget if budget else 0.0)
            lr = _lr_at(cfg, epoch, global_step, progress_frac)
            for g in optim.param_groups:
                g["lr"] = lr * g.get("lr_scale", 1.0)
            x = model_input(batch, device)
            targets = loss_targets(batch, device)
            ctx = torch.autocast(device.type, dtype=amp_dtype) if amp_dtype is not None else nullcontext()
            with ctx:
                out = net(x)
            loss_cfg = model.config.loss
            if global_step < cfg.unc_start_step:
                loss_cfg = dataclasses.replace(loss_cfg, lambda_u=0.0)
            terms = xvo_loss(_float_output(out), targets, loss_cfg)
            loss = terms["total"]
            log_now = main and ((global_step + 1) % cfg.log_every == 0 or global_step + 1 == total_steps)
            monitor.observe(out.pose.float(), torch.cat((targets["translation"], targets["euler"]), 1),
                            targets["pose_valid"])
            optim.zero_grad(set_to_none=True)
            finite = bool(torch.isfinite(loss))
            if finite:
                scaler.scale(loss).backward()
                if log_now:
                    monitor.observe_grads()
                if cfg.optim.grad_clip > 0:
                    scaler.unscale_(optim)
                    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
                    finite = bool(torch.isfinite(norm)) or cfg.amp == "fp16"  # fp16: the scaler skips
            if not finite:
                # Skip the update: one bad batch (a NaN label, an overflow) must not poison the weights.
                bad_steps += 1
                if bad_steps >= cfg.max_bad_steps:
                    raise FloatingPointError(
                        f"{bad_steps} steps in a row with a non-finite loss or gradient (last: epoch {epoch}, "
                        f"step {global_step + 1}, loss {loss.item()}); lower optim.lr or check the labels")
                optim.zero_grad(set_to_none=True)
                continue
            bad_steps = 0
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
                       **monitor.record(global_step),
                       "pairs_per_s": n_window * world / max(dt, 1e-9),
                       "time_s": time.perf_counter() - t_start}
                logger.log(rec, global_step)
                window, t_window, n_window = {}, time.perf_counter(), 0
                if monitor.collapse is not None and not warned:
                    warned = True
                    if progress:
                        bar.write(monitor.warning())
                    else:
                        print(monitor.warning(), flush=True)
            trained_s = time.perf_counter() - t_start
            if main and cfg.keep_every_s > 0 and trained_s >= next_keep:
                next_keep += cfg.keep_every_s
                model.save(run / f"step_{global_step:06d}.safetensors",
                           training={"global_step": global_step, "trained_s": trained_s})
            if main and cfg.ckpt_every and global_step % cfg.ckpt_every == 0:
                _save(model, optim, run, epoch, step_in_epoch + 1, global_step, cfg, trained_s=trained_s)
            if global_step >= total_steps or (budget is not None and trained_s >= budget):
                done = True
                break
        epoch_finished = not done or step_in_epoch + 1 == steps_per_epoch
        trained_s = time.perf_counter() - t_start
        if main:
            if epoch_finished:
                _save(model, optim, run, epoch + 1, 0, global_step, cfg, trained_s=trained_s)
            else:
                _save(model, optim, run, epoch, step_in_epoch + 1, global_step, cfg, trained_s=trained_s)
            if cfg.val and ((epoch + 1) % cfg.val_every == 0 or done):
                val_result = validate(model, cfg.val, run, epoch, logger, global_step)
                model.train()
        if distributed:
            torch.distributed.barrier()
    bar.close()
    logger.close()
    monitor.close()
    final = run / "model.safetensors"
    health = {"collapse": monitor.collapse, "last": _last_health(logger.path) if main else {}}
    if main:
        model.save(final, training={"name": cfg.name, "global_step": global_step, "epochs": epoch + 1,
                                    "data": [dataclasses.asdict(s) for s in cfg.data],
                                    "final_loss": last_loss, "health": health})
        summary = {"name": cfg.name, "steps": global_step, "epochs": epoch + 1, "trained_s": trained_s,
                   "first_loss": _finite_or_none(first_loss), "last_loss": _finite_or_none(last_loss),
                   "model": str(final), "health": health, "collapsed": monitor.collapse is not None}
        write_text_atomic(run / "summary.json", json.dumps(summary, indent=2) + "\n")
        from .plots import plot_training_log

        if logger.path.is_file():
            plot_training_log(logger.path, run / "training.png")
    if distributed:
        torch.distributed.destroy_process_group()
    return TrainResult(final, global_step, epoch + 1, last_loss, first_loss, val_result, health)


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _last_health(log: Path) -> dict[str, float]:
    """The newest health/* figures of a log.jsonl (empty when none)."""
    if not log.is_file():
        return {}
    for line in reversed(log.read_text().splitlines()):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        h = {k: v for k, v in rec.items() if k.startswith("health/")}
        if h:
            return h
    return {}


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
