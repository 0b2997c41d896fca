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
import hashlib
import json
import math
import os
import pickle
import secrets
import shutil
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import InputError
from ..fileio import atomic_path, read_json, write_json_atomic, write_text_atomic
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
    epoch_steps: int = 0
    """Steps into an epoch that was not finished (``epochs`` counts complete epochs only)."""
    trained_steps: int = 0
    """Steps trained by this call: 0 when the run was already complete."""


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


# --------------------------------------------------------------------------- the resume point

RESUME_DIR = "last"
RESUME_FORMAT = "xvo-resume/1"
_RESUME_FILES = ("model.safetensors", "model.json", "state.pt")
_STATE_KEYS = ("optimizer", "epoch", "step_in_epoch", "global_step")

RESUME_MAY_DIFFER: tuple[str, ...] = (
    "out", "name", "resume", "device", "workers", "log_every", "ckpt_every", "keep_every_s", "val_every",
    "epochs", "max_steps", "time_budget_s", "collapse_threshold", "collapse_start_step", "max_bad_steps",
)
"""Keys a resumed run may change: where it runs, what it logs and how long it goes on. Every
other key changes what is trained (a resume with one changed is refused unless ``resume: force``).
With ``optim.schedule: cosine`` a changed length rescales the rest of the decay."""


@dataclass
class _ResumePoint:
    folder: Path
    weights: Path
    state: Path
    step: int
    config: dict[str, Any] | None
    """The configuration the checkpoint was trained with (None: unknown, an old run folder)."""
    world: int = 1


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _save(model, optim, run: Path, epoch: int, step_in_epoch: int, global_step: int, cfg: TrainConfig,
          trained_s: float = 0.0, world: int = 1) -> Path:
    """Write the resume point atomically as a whole: weights and optimiser state go into a fresh
    folder whose manifest (written last) holds the step, the configuration and every file's
    SHA-256; the folder then replaces ``last/``. A kill before the swap leaves the previous
    ``last/`` untouched; a kill between its two renames leaves both folders complete (the newer
    is taken on resume, :func:`_find_resume_point`)."""
    info = {"name": cfg.name, "epoch": epoch, "step_in_epoch": step_in_epoch, "global_step": global_step,
            "data": [dataclasses.asdict(s) for s in cfg.data]}
    tmp = run / f".{RESUME_DIR}.{os.getpid()}-{secrets.token_hex(4)}.part"  # mkdir: the umask's modes, unlike mkdtemp
    tmp.mkdir()
    model.save(tmp / "model.safetensors", training=info)
    state = {"optimizer": optim.state_dict(), "epoch": epoch, "step_in_epoch": step_in_epoch,
             "global_step": global_step, "trained_s": float(trained_s)}
    _write_state(state, tmp / "state.pt")
    write_json_atomic(tmp / "manifest.json", {
        "format": RESUME_FORMAT, "global_step": global_step, "epoch": epoch, "step_in_epoch": step_in_epoch,
        "world_size": world, "config": dataclasses.asdict(cfg),
        "files": {name: _sha256(tmp / name) for name in _RESUME_FILES}})
    final = run / RESUME_DIR
    old = tmp.with_suffix(".old")
    if final.exists():
        os.rename(final, old)
    os.rename(tmp, final)
    # what killed saves left (incomplete .part folders, a superseded .old) and an old run
    # folder's pair of files: all written by this trainer, now replaced by last/
    for p in run.glob(f".{RESUME_DIR}.*"):
        shutil.rmtree(p, ignore_errors=True)
    for name in ("last.safetensors", "last.json", "last_state.pt"):
        (run / name).unlink(missing_ok=True)
    return final


def _write_state(state: dict[str, Any], path: Path) -> None:
    torch.save(state, path)


def _verify(folder: Path) -> _ResumePoint | str:
    """The resume point in ``folder``, or why it cannot be used."""
    manifest = folder / "manifest.json"
    if not manifest.is_file():
        return "no manifest.json (the save did not finish)"
    try:
        m = read_json(manifest, "resume manifest", expect=dict)
    except InputError as e:
        return str(e)
    files = m.get("files")
    if m.get("format") != RESUME_FORMAT or not isinstance(files, dict) or not isinstance(m.get("global_step"), int):
        return f"{manifest}: not a resume manifest of xvo train (expected format {RESUME_FORMAT!r})"
    for name in _RESUME_FILES:
        f = folder / name
        if not f.is_file():
            return f"{f}: missing"
        if files.get(name) != _sha256(f):
            return f"{f}: its SHA-256 differs from the manifest's (truncated or replaced)"
    config = m.get("config") if isinstance(m.get("config"), dict) else None
    return _ResumePoint(folder, folder / "model.safetensors", folder / "state.pt", m["global_step"], config,
                        int(m.get("world_size", 1)))


def _find_resume_point(run: Path) -> _ResumePoint | None:
    """The newest complete, verified resume point of ``run`` (None: there is none to resume).

    Candidates: ``last/``, the folders a killed save left (a ``.last.*.part`` with its manifest,
    a ``.last.*.old``), and an old run folder's ``last.safetensors`` + ``last_state.pt``. When
    none verifies but some exist, an :class:`InputError` says why the first cannot be used."""
    found: list[_ResumePoint] = []
    problems: list[str] = []
    for folder in [run / RESUME_DIR, *sorted(run.glob(f".{RESUME_DIR}.*"))]:
        if not folder.is_dir() or (folder.suffix == ".part" and not (folder / "manifest.json").is_file()):
            continue  # a save killed before its manifest: never a resume point, removed by the next save
        got = _verify(folder)
        if isinstance(got, _ResumePoint):
            found.append(got)
        else:
            problems.append(got)
    legacy = run / "last.safetensors", run / "last_state.pt"
    if not found and legacy[0].is_file() and legacy[1].is_file():
        found.append(_legacy_point(run, *legacy))
    if found:
        return max(found, key=lambda r: r.step)
    if problems:
        raise InputError(f"the resume point is incomplete or damaged ({problems[0]}) and no earlier complete "
                         "checkpoint is left; start over with resume=false (or use another out)", run / RESUME_DIR)
    return None


def _legacy_point(run: Path, weights: Path, state_file: Path) -> _ResumePoint:
    """An old run folder's two files, written one after the other: usable only when their steps agree."""
    from ..model.checkpoint import read_sidecar

    step = read_sidecar(weights).get("training", {}).get("global_step")
    state = _load_state(state_file, "cpu")
    if step != state["global_step"]:
        raise InputError(f"the weights are of step {step} but the optimiser state of step {state['global_step']}: "
                         "a kill between the two writes; start over with resume=false (or use another out)",
                         state_file)
    config = None
    if (run / "config.yaml").is_file():
        import yaml

        from ..fileio import read_text

        try:
            loaded = yaml.safe_load(read_text(run / "config.yaml", "config.yaml"))
            config = loaded if isinstance(loaded, dict) else None
        except (InputError, yaml.YAMLError):
            config = None
    return _ResumePoint(run, weights, state_file, int(step), config)


def _load_state(path: Path, device: torch.device | str) -> dict[str, Any]:
    """The training state of ``path``; a truncated or foreign file is an :class:`InputError` naming it."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except (OSError, EOFError, pickle.UnpicklingError, RuntimeError, ValueError) as e:
        why = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
        raise InputError(f"cannot read the training state ({why}): truncated, or not written by xvo train; "
                         "start over with resume=false (or use another out)", path) from None
    missing = [k for k in _STATE_KEYS if k not in state] if isinstance(state, dict) else list(_STATE_KEYS)
    if missing:
        raise InputError(f"not a training state of xvo train (missing {', '.join(missing)})", path)
    return state


def _nested(d: dict[str, Any], key: str) -> Any:
    for part in key.split("."):
        d = d.get(part) if isinstance(d, dict) else None  # type: ignore[assignment]
    return d


def _resume_changes(point: _ResumePoint, cfg: TrainConfig, world: int) -> list[str]:
    """``key (old -> new)`` for every setting that differs from the checkpoint's and changes the run."""
    from ..model.checkpoint import config_diff

    changes = []
    if point.config is not None:
        new = dataclasses.asdict(cfg)
        for key in config_diff(point.config, new):
            if key.split(".")[0] not in RESUME_MAY_DIFFER:
                a, b = repr(_nested(point.config, key)), repr(_nested(new, key))
                changes.append(f"{key} ({a[:40]} -> {b[:40]})")
    if point.world != world:
        changes.append(f"processes ({point.world} -> {world}, the global batch)")
    return changes


def _trim_log(path: Path, last_step: int) -> None:
    """Keep the records of ``log.jsonl`` up to the resume point's step: a killed run may have
    logged steps past its checkpoint (the resumed run logs them again) and may have left a torn
    last line (new records must not be appended onto it)."""
    if not path.is_file():
        return
    keep, dropped = [], 0
    data = path.read_bytes()
    for line in data.split(b"\n"):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            dropped += 1
            continue
        if isinstance(rec, dict) and isinstance(rec.get("step"), int | float) and rec["step"] <= last_step:
            keep.append(line)
        else:
            dropped += 1
    if dropped or (data and not data.endswith(b"\n")):
        with atomic_path(path) as tmp:
            tmp.write_bytes(b"".join(line + b"\n" for line in keep))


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

    start_epoch, start_step, global_step = 0, 0, 0
    point = _find_resume_point(run) if cfg.resume else None
    resumed = point is not None
    if point is not None:
        from ..model.checkpoint import load_weights

        changes = _resume_changes(point, cfg, world)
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
    model.to(device)
    optim = _optimizer(cfg, model)
    state: dict[str, Any] = {}
    if point is not None:
        state = _load_state(point.state, device)
        same_optim = point.config is None or _nested(point.config, "optim.name") == cfg.optim.name
        if same_optim:
            try:
                optim.load_state_dict(state["optimizer"])
            except (ValueError, KeyError, TypeError) as e:  # other parameters (a forced change of freeze)
                raise InputError(f"the optimiser state does not fit this model's parameters ({e}); start over "
                                 "with resume=false (or use another out)", point.state) from None
        elif main:  # resume=force with another optimiser: its state would not fit
            print(f"resume: optimiser changed to {cfg.optim.name}; it starts with a fresh state", flush=True)
        start_epoch, start_step, global_step = state["epoch"], state["step_in_epoch"], state["global_step"]
    if main:  # only now: a refused or failed resume leaves the run's record as it was
        write_text_atomic(run / "config.yaml", yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False))
        _trim_log(run / "log.jsonl", global_step)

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
    was_complete, start_global = done, global_step
    # complete epochs: a resume point's epoch counts them (mid-epoch it is the unfinished one)
    epochs_done, epoch_steps = start_epoch, start_step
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
        epochs_done, epoch_steps = (epoch + 1, 0) if epoch_finished else (epoch, step_in_epoch + 1)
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
    if was_complete:  # a rerun of a finished run trains nothing: report the run as it was
        first_loss, last_loss = _logged_losses(logger.path)
    if main and not (was_complete and final.is_file()):
        model.save(final, training={"name": cfg.name, "global_step": global_step, "epochs": epochs_done,
                                    "epoch_steps": epoch_steps, "data": [dataclasses.asdict(s) for s in cfg.data],
                                    "final_loss": last_loss, "health": health})
        summary = {"name": cfg.name, "steps": global_step, "epochs": epochs_done, "epoch_steps": epoch_steps,
                   "trained_s": trained_s, "first_loss": _finite_or_none(first_loss),
                   "last_loss": _finite_or_none(last_loss), "model": str(final), "health": health,
                   "collapsed": monitor.collapse is not None}
        write_text_atomic(run / "summary.json", json.dumps(summary, indent=2) + "\n")
        from .plots import plot_training_log

        if logger.path.is_file():
            plot_training_log(logger.path, run / "training.png")
    if distributed:
        torch.distributed.destroy_process_group()
    return TrainResult(final, global_step, epochs_done, last_loss, first_loss, val_result, health,
                       epoch_steps=epoch_steps, trained_steps=global_step - start_global)


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _logged_losses(log: Path) -> tuple[float, float]:
    """First and last ``loss/total`` of a log.jsonl (NaN where there is none)."""
    losses = []
    if log.is_file():
        for line in log.read_text(errors="replace").splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict) and isinstance(rec.get("loss/total"), int | float):
                losses.append(float(rec["loss/total"]))
    return (losses[0], losses[-1]) if losses else (math.nan, math.nan)


def _last_health(log: Path) -> dict[str, float]:
    """The newest health/* figures of a log.jsonl (empty when none)."""
    if not log.is_file():
        return {}
    for line in reversed(log.read_text(errors="replace").splitlines()):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if not isinstance(rec, dict):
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
