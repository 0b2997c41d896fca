"""The resume point of a training run: written atomically as a whole, verified before use.

``<out>/last/`` holds the weights (``model.safetensors`` + ``model.json``), the optimiser state
(``state.pt``) and, written last, ``manifest.json`` with the step, the configuration and every
file's SHA-256. A save goes to a fresh folder that then replaces ``last/``, so a kill at any point
leaves a complete resume point behind (docs/robustness.md).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import secrets
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from ..errors import InputError
from ..fileio import atomic_path, file_sha256, read_json, read_jsonl, write_json_atomic
from ..model.safeload import UnsafeCheckpointError, check_torch_archive
from .config import TrainConfig

if TYPE_CHECKING:
    from ..model import PoseNetwork

RESUME_DIR = "last"
RESUME_FORMAT = "xvo-resume/1"
_RESUME_FILES = ("model.safetensors", "model.json", "state.pt")
_STATE_KEYS = ("optimizer", "epoch", "step_in_epoch", "global_step")

RESUME_MAY_DIFFER: tuple[str, ...] = (
    "out", "name", "resume", "device", "workers", "log_every", "ckpt_every", "keep_every_s", "val_every",
    "epochs", "max_steps", "time_budget_s", "collapse_threshold", "collapse_start_step", "max_bad_steps",
    "precision", "amp",  # the arithmetic, not what is trained; ``auto`` differs between machines; amp: its old name
)
"""Keys a resumed run may change: where it runs, what it logs and how long it goes on. Every
other key changes what is trained (a resume with one changed is refused unless ``resume: force``).
With ``optim.schedule: cosine`` a changed length rescales the rest of the decay."""


@dataclass
class ResumePoint:
    folder: Path
    weights: Path
    state: Path
    step: int
    config: dict[str, Any] | None
    """The configuration the checkpoint was trained with (None: unknown)."""
    world: int = 1


def save_point(model: PoseNetwork, optim, run: Path, epoch: int, step_in_epoch: int, global_step: int, cfg: TrainConfig,
          trained_s: float = 0.0, world: int = 1) -> Path:
    """Write the resume point atomically as a whole: weights and optimiser state go into a fresh
    folder whose manifest (written last) holds the step, the configuration and every file's
    SHA-256; the folder then replaces ``last/``. A kill before the swap leaves the previous
    ``last/`` untouched; a kill between its two renames leaves both folders complete (the newer
    is taken on resume, :func:`find_resume_point`)."""
    info = {"name": cfg.name, "epoch": epoch, "step_in_epoch": step_in_epoch, "global_step": global_step,
            "data": [dataclasses.asdict(s) for s in cfg.data]}
    tmp = run / f".{RESUME_DIR}.{os.getpid()}-{secrets.token_hex(4)}.part"  # mkdir: the umask's modes, unlike mkdtemp
    tmp.mkdir()
    model.save(tmp / "model.safetensors", training=info)
    state = {"optimizer": optim.state_dict(), "epoch": epoch, "step_in_epoch": step_in_epoch,
             "global_step": global_step, "trained_s": float(trained_s)}
    write_state(state, tmp / "state.pt")
    write_json_atomic(tmp / "manifest.json", {
        "format": RESUME_FORMAT, "global_step": global_step, "epoch": epoch, "step_in_epoch": step_in_epoch,
        "world_size": world, "config": dataclasses.asdict(cfg),
        "files": {name: file_sha256(tmp / name) for name in _RESUME_FILES}})
    final = run / RESUME_DIR
    old = tmp.with_suffix(".old")
    if final.exists():
        os.rename(final, old)
    os.rename(tmp, final)
    # what killed saves left (incomplete .part folders, a superseded .old): written by this
    # trainer, now replaced by last/
    for p in run.glob(f".{RESUME_DIR}.*"):
        shutil.rmtree(p, ignore_errors=True)
    return final


def write_state(state: dict[str, Any], path: Path) -> None:
    torch.save(state, path)


def verify_point(folder: Path) -> ResumePoint | str:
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
        if files.get(name) != file_sha256(f):
            return f"{f}: its SHA-256 differs from the manifest's (truncated or replaced)"
    config = m.get("config") if isinstance(m.get("config"), dict) else None
    return ResumePoint(folder, folder / "model.safetensors", folder / "state.pt", m["global_step"], config,
                        int(m.get("world_size", 1)))


def find_resume_point(run: Path) -> ResumePoint | None:
    """The newest complete, verified resume point of ``run`` (None: there is none to resume).

    Candidates: ``last/`` and the folders a killed save left (a ``.last.*.part`` with its manifest,
    a ``.last.*.old``). When none verifies but some exist, an :class:`InputError` says why the
    first cannot be used."""
    found: list[ResumePoint] = []
    problems: list[str] = []
    for folder in [run / RESUME_DIR, *sorted(run.glob(f".{RESUME_DIR}.*"))]:
        if not folder.is_dir() or (folder.suffix == ".part" and not (folder / "manifest.json").is_file()):
            continue  # a save killed before its manifest: never a resume point, removed by the next save
        got = verify_point(folder)
        if isinstance(got, ResumePoint):
            found.append(got)
        else:
            problems.append(got)
    if found:
        return max(found, key=lambda r: r.step)
    if problems:
        raise InputError(f"the resume point is incomplete or damaged ({problems[0]}) and no earlier complete "
                         "checkpoint is left; start over with resume=false (or use another out)", run / RESUME_DIR)
    return None


def load_state(path: Path, device: torch.device | str) -> dict[str, Any]:
    """The training state of ``path``; a truncated or foreign file is an :class:`InputError` naming it."""
    try:
        check_torch_archive(path)
        state = torch.load(path, map_location=device, weights_only=True)
    except (OSError, EOFError, pickle.UnpicklingError, RuntimeError, ValueError) as e:
        if isinstance(e, UnsafeCheckpointError):
            raise
        why = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
        why = why.removeprefix(f"{path}: ")
        raise InputError(f"cannot read the training state ({why}): truncated, or not written by xvo train; "
                         "start over with resume=false (or use another out)", path) from None
    missing = [k for k in _STATE_KEYS if k not in state] if isinstance(state, dict) else list(_STATE_KEYS)
    if missing:
        raise InputError(f"not a training state of xvo train (missing {', '.join(missing)})", path)
    return state


_ABSENT = object()


def nested_get(d: dict[str, Any], key: str, missing: Any = None) -> Any:
    for part in key.split("."):
        if not (isinstance(d, dict) and part in d):
            return missing
        d = d[part]
    return d


def resume_changes(point: ResumePoint, cfg: TrainConfig, world: int) -> list[str]:
    """``key (old -> new)`` for every setting that differs from the checkpoint's and changes the run."""
    from ..model.checkpoint import config_diff

    changes = []
    if point.config is not None:
        new = dataclasses.asdict(cfg)
        defaults = dataclasses.asdict(type(cfg)())
        for key in config_diff(point.config, new):
            if nested_get(point.config, key, _ABSENT) is _ABSENT and nested_get(new, key) == nested_get(defaults, key):
                continue  # a setting added after the checkpoint was written, at the behaviour it had then
            if key.split(".")[0] not in RESUME_MAY_DIFFER:
                a, b = repr(nested_get(point.config, key)), repr(nested_get(new, key))
                changes.append(f"{key} ({a[:40]} -> {b[:40]})")
    if point.world != world:
        changes.append(f"processes ({point.world} -> {world}, the global batch)")
    return changes


def trim_log(path: Path, last_step: int) -> None:
    """Keep the records of ``log.jsonl`` up to the resume point's step: a killed run may have
    logged steps past its checkpoint (the resumed run logs them again) and may have left a torn
    last line (new records must not be appended onto it)."""
    if not path.is_file():
        return
    keep = [rec for rec in read_jsonl(path) if isinstance(rec.get("step"), int | float) and rec["step"] <= last_step]
    data = "".join(json.dumps(rec) + "\n" for rec in keep).encode()  # as _Logger wrote them
    if data != path.read_bytes():
        with atomic_path(path) as tmp:
            tmp.write_bytes(data)
