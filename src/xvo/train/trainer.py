"""Training loop for teachers and students, on one device or many (torchrun).

A run folder holds everything a run needs to continue after being killed::

    <out>/config.yaml           the resolved configuration (written once the resume checks pass)
    <out>/last/                 the resume point, one folder renamed into place as a whole:
        model.safetensors       weights (+ model.json sidecar)
        state.pt                optimiser state, epoch and step (tensors and numbers only)
        manifest.json           written last: step, configuration, SHA-256 of every file
    <out>/model.safetensors     the final model (+ model.json)
    <out>/best.safetensors      best validation t_rel, else ATE (when ``val`` is set; score in best_score.json)
    <out>/log.jsonl             one JSON line per logging step / validation
    <out>/tb/                   TensorBoard events (when tensorboard is installed)
    <out>/training.png          loss terms and validation figures against the step

Rerunning the same command resumes from ``last/`` (verified against its manifest; a changed
configuration is refused unless ``resume: force``). A kill at any moment leaves either the new
resume point or the previous complete one.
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
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ..device import resolve_device
from ..errors import InputError
from ..fileio import read_jsonl, write_text_atomic
from ..model.runtime import to_channels_last, train_channels_last, train_precision
from .config import TrainConfig
from .monitor import HealthMonitor
from .resume import (
    find_resume_point,
    load_state,
    nested_get,
    resume_changes,
    save_point,
    trim_log,
)
from .setup import (
    _labelled_pairs,
    _Logger,
    _lr_at,
    _optimizer,
    _set_pose_statistics,
    build_dataset,
    freeze,
    load_encoder_init,
    load_init,
    model_for_run,
)
from .targets import loss_targets, model_input
from .validate import validate

if TYPE_CHECKING:
    from ..model import PoseNetwork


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
    epoch_steps: int = 0
    """Steps into an epoch that was not finished (``epochs`` counts complete epochs only)."""
    trained_steps: int = 0
    """Steps trained by this call: 0 when the run was already complete."""


# --------------------------------------------------------------------------- the loop


def train(cfg: TrainConfig, progress: bool = True) -> TrainResult:
    """Train per ``cfg``; returns where the final model is. Resumes from ``<out>/last``.

    The steps, in order: :func:`_init_process` (torchrun, device, seed), :func:`_build` (model and
    data, checked), :func:`_restore` (the resume point, or a fresh start; optimiser),
    :func:`_record_start` (config.yaml, log.jsonl trimmed to the resume point), then
    :class:`_Loop` trains epoch by epoch (logging, checkpoints, validation) and saves the final
    model."""
    proc = _init_process(cfg)
    run = Path(cfg.run_dir)
    model, ds = _build(cfg)
    run.mkdir(parents=True, exist_ok=True)  # after the data checks: a bad dataset leaves no empty run folder
    optim, start = _restore(cfg, proc, run, model, ds)
    if proc.main:  # only now: a refused or failed resume leaves the run's record as it was
        _record_start(cfg, run, start.global_step)
    loop = _Loop(cfg, proc, run, model, optim, ds, start, progress)
    loop.run_epochs()
    result = loop.finish()
    if proc.distributed:
        torch.distributed.destroy_process_group()
    return result


def _dist_env() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


@dataclass
class _Process:
    """This process's place in the run: one of ``world`` (torchrun), and its device."""

    world: int
    rank: int
    device: torch.device

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        """Rank 0: the process that logs and saves."""
        return self.rank == 0


def _init_process(cfg: TrainConfig) -> _Process:
    """Join the process group (under torchrun), pick the device and seed this process."""
    world, rank, local_rank = _dist_env()
    if world > 1:
        import torch.distributed as dist

        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    device = resolve_device(cfg.device, local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    torch.manual_seed(cfg.seed + rank)
    return _Process(world, rank, device)


def _build(cfg: TrainConfig):
    """The model and the training pairs, refused up front where they cannot train together."""
    model = model_for_run(cfg)
    if cfg.batch_size < 2 and any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules()):
        raise InputError(f"batch_size {cfg.batch_size}: model {model.config.name!r} has BatchNorm layers, "
                         "which need at least 2 pairs a batch")
    ds = build_dataset(cfg.data, model.config, cfg, train=True)
    if _labelled_pairs(ds) == 0:
        raise InputError("no pair of the training data has a pose label (ground-truth poses or kept pseudo-labels)")
    return model, ds


@dataclass
class _Start:
    """Where training starts: 0 for a new run, the resume point's counters for a resumed one."""

    epoch: int = 0
    step_in_epoch: int = 0
    global_step: int = 0
    trained_s: float = 0.0


def _restore(cfg: TrainConfig, proc: _Process, run: Path, model: PoseNetwork, ds) -> tuple[torch.optim.Optimizer, _Start]:
    """Resume from the run's resume point (weights, optimiser state, counters) or start afresh
    (``init`` / ``init_encoder``, the pose statistics); freeze, move to the device and build the
    optimiser. A resume whose configuration changes the run is refused unless ``resume: force``."""
    point = find_resume_point(run) if cfg.resume else None
    if point is not None:
        from ..model.checkpoint import load_weights

        changes = resume_changes(point, cfg, proc.world)
        if changes and cfg.resume != "force":
            raise InputError(f"the configuration differs from the checkpoint's (step {point.step}) in what changes "
                             f"the run: {'; '.join(changes)}; to continue with the new settings set resume=force, "
                             "to start over resume=false (or use another out)", point.folder)
        load_weights(model, point.weights)  # a changed model config is a clear error
    else:
        if cfg.init:
            load_init(model, cfg.init)
        elif cfg.init_encoder:
            load_encoder_init(model, cfg.init_encoder)
        if model.head.standardize:
            _set_pose_statistics(model, ds, cfg.augment.flip_prob)
    if cfg.freeze:
        freeze(model, cfg.freeze)
    model.to(proc.device)
    precision = train_precision(cfg.precision, proc.device)
    if train_channels_last(cfg.channels_last, proc.device, precision, model):
        model.to(memory_format=torch.channels_last)  # before the optimiser: its state follows the layout
    optim = _optimizer(cfg, model)
    if point is None:
        return optim, _Start()
    state = load_state(point.state, proc.device)
    same_optim = point.config is None or nested_get(point.config, "optim.name") == cfg.optim.name
    if same_optim:
        try:
            optim.load_state_dict(state["optimizer"])
        except (ValueError, KeyError, TypeError) as e:  # other parameters (a forced change of freeze)
            raise InputError(f"the optimiser state does not fit this model's parameters ({e}); start over "
                             "with resume=false (or use another out)", point.state) from None
    elif proc.main:  # resume=force with another optimiser: its state would not fit
        print(f"resume: optimiser changed to {cfg.optim.name}; it starts with a fresh state", flush=True)
    return optim, _Start(state["epoch"], state["step_in_epoch"], state["global_step"],
                         float(state.get("trained_s", 0.0)))


def _record_start(cfg: TrainConfig, run: Path, global_step: int) -> None:
    """Write the resolved configuration and drop what log.jsonl holds past the starting step."""
    import yaml

    write_text_atomic(run / "config.yaml", yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False))
    trim_log(run / "log.jsonl", global_step)


class _Loop:
    """The training loop: its counters, the window of losses between two log records, the
    progress bar, the logger and the health monitor. :meth:`run_epochs` trains,
    :meth:`finish` saves the final model and returns the :class:`TrainResult`."""

    def __init__(self, cfg: TrainConfig, proc: _Process, run: Path, model: PoseNetwork, optim: torch.optim.Optimizer, ds,
                 start: _Start, progress: bool):
        from tqdm import tqdm

        from ..data.dataset import make_loader, speed_balance_weights

        self.cfg, self.proc, self.run, self.model, self.optim = cfg, proc, run, model, optim
        self.net = model
        if proc.distributed:
            from torch.nn.parallel import DistributedDataParallel

            device = proc.device
            self.net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
        weights = speed_balance_weights(ds.pair_steps(), cfg.speed_balance) if cfg.speed_balance else None
        self.loader = make_loader(ds, cfg.batch_size, workers=cfg.workers, shuffle=True, seed=cfg.seed,
                                  num_replicas=proc.world, rank=proc.rank, weights=weights)
        self.steps_per_epoch = len(self.loader)
        if self.steps_per_epoch == 0:
            raise InputError(f"{len(ds)} pairs are fewer than one batch of {cfg.batch_size} per process")
        total_steps = cfg.epochs * self.steps_per_epoch
        if cfg.max_steps is not None:
            total_steps = min(total_steps, cfg.max_steps)
        self.total_steps = total_steps

        self.precision = train_precision(cfg.precision, proc.device)
        self.channels_last = train_channels_last(cfg.channels_last, proc.device, self.precision, model)
        self.amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(self.precision)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.precision == "fp16")
        self.logger = _Logger(run, proc.main)
        collapse_start = cfg.collapse_start_step
        if collapse_start is None:  # a fifth of the run; a time-budgeted run has no known length: step 100
            collapse_start = 100 if cfg.time_budget_s is not None else max(100, min(1000, total_steps // 5))
        self.monitor = HealthMonitor(model, threshold=cfg.collapse_threshold, start_step=collapse_start)
        self.budget = budget = cfg.time_budget_s
        self.start = start
        self.trained_s = start.trained_s
        self.t_start = time.perf_counter() - self.trained_s
        self.bad_steps = 0
        self.next_keep = ((math.floor(self.trained_s / cfg.keep_every_s) + 1) * cfg.keep_every_s
                          if cfg.keep_every_s > 0 else math.inf)
        model.train()
        self.global_step = start.global_step
        self.first_loss = self.last_loss = math.nan
        self.window: dict[str, list[float]] = {}
        self.t_window, self.n_window = time.perf_counter(), 0
        self.progress = progress
        # A time-budgeted run's step count is not known in advance: the bar counts steps and time.
        bar_total = total_steps if (budget is None or cfg.max_steps is not None) else None
        self.bar = tqdm(total=bar_total, initial=self.global_step, unit="step", disable=not (progress and proc.main),
                        desc=cfg.name if budget is None else f"{cfg.name} ({budget:.0f} s)")
        self.val_result: dict[str, Any] | None = None
        self.warned = False
        self.done = self._finished()
        self.was_complete = self.done
        # complete epochs: a resume point's epoch counts them (mid-epoch it is the unfinished one)
        self.epochs_done, self.epoch_steps = start.epoch, start.step_in_epoch

    def _finished(self) -> bool:
        return self.global_step >= self.total_steps or (self.budget is not None and self.trained_s >= self.budget)

    def run_epochs(self) -> None:
        """Train from the start point until the epochs, ``max_steps`` or the time budget run out."""
        cfg, start = self.cfg, self.start
        for epoch in range(start.epoch, cfg.epochs):
            if self.done:
                break
            skip = start.step_in_epoch if epoch == start.epoch else 0  # resuming mid-epoch: those batches were used
            self.loader.sampler.set_epoch(epoch, skip=skip * cfg.batch_size)
            step_in_epoch = skip - 1
            for step_in_epoch, batch in enumerate(self.loader, start=skip):
                if not self._step(batch, epoch):
                    continue  # a skipped update: nothing to log or save
                self._log(epoch)
                self.trained_s = time.perf_counter() - self.t_start
                self._save_periodic(epoch, step_in_epoch)
                if self._finished():
                    self.done = True
                    break
            self._end_epoch(epoch, step_in_epoch)

    def _exact_flow(self, batch, device) -> dict[str, Any]:
        """The flow arguments of the network for ``exact_flow_prob``: ``flow`` (B, 2, H, W), the
        exact flow for the pairs drawn to read it, NaN for the others (they read DIS's), and
        ``rescale_dis``; none when no pair of the batch reads it. With ``replace-rescale`` every
        pair with an exact flow carries it, and ``rescale_dis`` marks those not drawn."""
        p, use_mode = self.cfg.exact_flow_prob, self.cfg.exact_flow_use
        if p <= 0 or "flow" not in batch:
            return {}
        g = torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + self.global_step)
        valid = batch["flow_valid"].bool()
        use = (torch.rand(len(batch["flow"]), generator=g) < p) & valid
        carry = valid if use_mode == "replace-rescale" else use
        if not bool(carry.any()):
            return {}
        flow = batch["flow"].float().clone()
        flow[~batch["flow_mask"].bool().unsqueeze(1).expand_as(flow)] = float("nan")  # off the frame: DIS there
        flow[~carry] = float("nan")
        rescale = (carry & ~use) if use_mode == "replace-rescale" else use_mode == "rescale"
        args = {"flow": flow.to(device), "rescale_dis": rescale}
        if self.cfg.dis_gain_by_row:
            args["rescale_by_row"] = True
        return args

    def _flow_args(self, batch, device, size: tuple[int, int]) -> dict[str, Any]:
        """The keyword arguments a flow network's forward takes in training: the exact flow
        (:meth:`_exact_flow`) and the upper scene's depth jitter (``flow_depth_jitter``)."""
        args = self._exact_flow(batch, device)
        if self.cfg.flow_depth_jitter > 1.0:
            from .flow_jitter import depth_jitter

            # a stream of its own (+ 7): the exact-flow draw of the same step keeps its numbers
            g = torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + self.global_step + 7)
            args["depth_gain"] = depth_jitter(batch, size, self.cfg.flow_depth_jitter, g)
        return args

    def _step(self, batch, epoch: int) -> bool:
        """One optimiser step on ``batch``; False when it was skipped (a non-finite loss or gradient)."""
        from ..model.losses import xvo_loss

        cfg, model, optim, device = self.cfg, self.model, self.optim, self.proc.device
        elapsed = time.perf_counter() - self.t_start
        progress_frac = max(self.global_step / self.total_steps, elapsed / self.budget if self.budget else 0.0)
        lr = _lr_at(cfg, epoch, self.global_step, progress_frac)
        for g in optim.param_groups:
            g["lr"] = lr * g.get("lr_scale", 1.0)
        x = model_input(batch, device)
        if self.channels_last:
            x = to_channels_last(x)
        targets = loss_targets(batch, device)
        ctx = torch.autocast(device.type, dtype=self.amp_dtype) if self.amp_dtype is not None else nullcontext()
        with ctx:
            out = self.net(x, **self._flow_args(batch, device, tuple(x.shape[-2:])))
        loss_cfg = model.config.loss
        if self.global_step < cfg.unc_start_step:
            loss_cfg = dataclasses.replace(loss_cfg, lambda_u=0.0)
        terms = xvo_loss(_float_output(out), targets, loss_cfg)
        loss = terms["total"]
        log_now = self.proc.main and ((self.global_step + 1) % cfg.log_every == 0
                                      or self.global_step + 1 == self.total_steps)
        self.monitor.observe(out.pose.float(), torch.cat((targets["translation"], targets["euler"]), 1),
                             targets["pose_valid"])
        optim.zero_grad(set_to_none=True)
        finite = bool(torch.isfinite(loss))
        if finite:
            self.scaler.scale(loss).backward()
            if log_now:
                self.monitor.observe_grads()
            if cfg.optim.grad_clip > 0:
                self.scaler.unscale_(optim)
                norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
                finite = bool(torch.isfinite(norm)) or self.precision == "fp16"  # fp16: the scaler skips
        if not finite:
            # Skip the update: one bad batch (a NaN label, an overflow) must not poison the weights.
            self.bad_steps += 1
            if self.bad_steps >= cfg.max_bad_steps:
                raise FloatingPointError(
                    f"{self.bad_steps} steps in a row with a non-finite loss or gradient (last: epoch {epoch}, "
                    f"step {self.global_step + 1}, loss {loss.item()}); lower optim.lr or check the labels")
            optim.zero_grad(set_to_none=True)
            return False
        self.bad_steps = 0
        self.scaler.step(optim)
        self.scaler.update()
        self.global_step += 1
        value = float(loss.detach())
        self.first_loss = value if math.isnan(self.first_loss) else self.first_loss
        self.last_loss = value
        for k, v in terms.items():
            self.window.setdefault(k, []).append(float(v.detach()))
        self.n_window += x.shape[0]
        self.lr = lr
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{value:.4f}", lr=f"{lr:.2e}")
        return True

    def _log(self, epoch: int) -> None:
        """Every ``log_every`` steps (and at the last): one log.jsonl record of the window's mean
        losses, the health figures and the throughput; the collapse warning, once."""
        cfg, step = self.cfg, self.global_step
        if self.proc.main and (step % cfg.log_every == 0 or step == self.total_steps):
            dt = time.perf_counter() - self.t_window
            rec = {"epoch": epoch, "step": step, "lr": self.lr,
                   **{f"loss/{k}": float(np.mean(v)) for k, v in self.window.items()},
                   **self.monitor.record(step),
                   "pairs_per_s": self.n_window * self.proc.world / max(dt, 1e-9),
                   "time_s": time.perf_counter() - self.t_start}
            self.logger.log(rec, step)
            self.window, self.t_window, self.n_window = {}, time.perf_counter(), 0
            if self.monitor.collapse is not None and not self.warned:
                self.warned = True
                if self.progress:
                    self.bar.write(self.monitor.warning())
                else:
                    print(self.monitor.warning(), flush=True)

    def _save_periodic(self, epoch: int, step_in_epoch: int) -> None:
        """A kept snapshot every ``keep_every_s`` of training, the resume point every ``ckpt_every`` steps."""
        cfg, step, main = self.cfg, self.global_step, self.proc.main
        if main and cfg.keep_every_s > 0 and self.trained_s >= self.next_keep:
            self.next_keep += cfg.keep_every_s
            self.model.save(self.run / f"step_{step:06d}.safetensors",
                            training={"global_step": step, "trained_s": self.trained_s})
        if main and cfg.ckpt_every and step % cfg.ckpt_every == 0:
            save_point(self.model, self.optim, self.run, epoch, step_in_epoch + 1, step, cfg, trained_s=self.trained_s)

    def _end_epoch(self, epoch: int, step_in_epoch: int) -> None:
        """The resume point at the end of an epoch (or where the run stopped in it), then validation."""
        cfg = self.cfg
        epoch_finished = not self.done or step_in_epoch + 1 == self.steps_per_epoch
        self.epochs_done, self.epoch_steps = (epoch + 1, 0) if epoch_finished else (epoch, step_in_epoch + 1)
        self.trained_s = time.perf_counter() - self.t_start
        if self.proc.main:
            if epoch_finished:
                save_point(self.model, self.optim, self.run, epoch + 1, 0, self.global_step, cfg, trained_s=self.trained_s)
            else:
                save_point(self.model, self.optim, self.run, epoch, step_in_epoch + 1, self.global_step, cfg,
                      trained_s=self.trained_s)
            if cfg.val and ((epoch + 1) % cfg.val_every == 0 or self.done):
                self.val_result = validate(self.model, cfg.val, self.run, epoch, self.logger, self.global_step)
                self.model.train()
        if self.proc.distributed:
            torch.distributed.barrier()

    def finish(self) -> TrainResult:
        """Close the bar, logger and monitor; on rank 0 save the final model, summary.json and
        training.png (a rerun of a complete run keeps them as they are)."""
        cfg, main, monitor, logger = self.cfg, self.proc.main, self.monitor, self.logger
        self.bar.close()
        logger.close()
        monitor.close()
        final = self.run / "model.safetensors"
        health = {"collapse": monitor.collapse, "last": _last_health(logger.path) if main else {}}
        first_loss, last_loss = self.first_loss, self.last_loss
        if self.was_complete:  # a rerun of a finished run trains nothing: report the run as it was
            first_loss, last_loss = _logged_losses(logger.path)
        if main and not (self.was_complete and final.is_file()):
            data = [dataclasses.asdict(s) for s in cfg.data]
            self.model.save(final, training={"name": cfg.name, "global_step": self.global_step,
                                             "epochs": self.epochs_done, "epoch_steps": self.epoch_steps,
                                             "data": data, "final_loss": last_loss, "health": health})
            summary = {"name": cfg.name, "steps": self.global_step, "epochs": self.epochs_done,
                       "epoch_steps": self.epoch_steps, "trained_s": self.trained_s,
                       "first_loss": _finite_or_none(first_loss), "last_loss": _finite_or_none(last_loss),
                       "model": str(final), "health": health, "collapsed": monitor.collapse is not None,
                       "channels_last": self.channels_last, "precision": self.precision}
            write_text_atomic(self.run / "summary.json", json.dumps(summary, indent=2) + "\n")
            from .plots import plot_training_log

            if logger.path.is_file():
                plot_training_log(logger.path, self.run / "training.png")
        return TrainResult(final, self.global_step, self.epochs_done, last_loss, first_loss, self.val_result,
                           health, epoch_steps=self.epoch_steps,
                           trained_steps=self.global_step - self.start.global_step)


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _logged_losses(log: Path) -> tuple[float, float]:
    """First and last ``loss/total`` of a log.jsonl (NaN where there is none)."""
    losses = [float(rec["loss/total"]) for rec in read_jsonl(log) if isinstance(rec.get("loss/total"), int | float)]
    return (losses[0], losses[-1]) if losses else (math.nan, math.nan)


def _last_health(log: Path) -> dict[str, float]:
    """The newest health/* figures of a log.jsonl (empty when none)."""
    for rec in reversed(read_jsonl(log)):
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
