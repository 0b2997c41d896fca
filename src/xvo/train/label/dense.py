"""Auxiliary pseudo-labels: run the labellers (:mod:`.labellers`) on every frame of a pool and
write the layout's ``mask/``, ``flow/`` and ``depth/`` folders at the label size.

Label size. A student's dense decoders predict at ``ModelConfig.dense_out_size`` (96 x 160 for
the ``paper`` preset) and the data loader resizes every label to it; labels written at that size
are read as they are, 5-7x faster than full-size 16-bit PNGs. The labellers run on the frames at
their own resolution and the driver converts (docs/layout.md, "Labels at the decoder's size"):

- flow: the mean of the valid vectors over each output pixel's footprint (OpenCV area
  resampling of flow x valid, divided by that of valid), valid where at least half the
  footprint was, and u scaled by w / W, v by h / H (pixels of the label grid);
- depth: the same valid-weighted mean, in metres (a resize does not change depth);
- masks: the class id at the output pixel centre's source pixel (the loader's own nearest rule).

Resuming. A task's files are written, each atomically, into ``<seq>/.aux-tmp/<folder>/`` with
the labeller's record beside it (``<folder>.json``); a rerun keeps every finished file and
labels only the rest, and a record of another labeller or size starts that scratch folder over.
When all files are there the folder is renamed into place in one step, so ``mask/``, ``flow/``
and ``depth/`` are either complete or absent and the sequence always satisfies the layout's
rules. ``meta.json`` gets ``aux_labels.<task>``: the labeller, its weights file and SHA-256, the
label size and the file count. A folder already there that no labeller of ours wrote (the
synthetic world's exact labels, KITTI's) is kept and reported, never replaced.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import InputError
from ...fileio import read_json, write_json_atomic
from .base import Labeller

TMP_DIR = ".aux-tmp"
FOLDERS = {"seg": "mask", "flow": "flow", "depth": "depth"}
ORDER = ("seg", "flow", "depth")


@dataclass
class AuxSummary:
    """What :func:`label_aux` did: files written now and kept from before, per task, and the
    (sequence, task) pairs whose folder was already there from another producer."""

    sequences: int = 0
    written: dict[str, int] = field(default_factory=dict)
    reused: dict[str, int] = field(default_factory=dict)
    foreign: list[tuple[str, str]] = field(default_factory=list)
    label_size: tuple[int, int] | None = None


MAX_LABEL_SIDE = 8192
"""The longest label side ``--label-size`` takes (larger than any camera this project reads)."""


def parse_size(text: str) -> tuple[int, int] | None:
    """``"96x160"`` -> (96, 160); ``"full"`` -> None (each frame's own size).

    >>> parse_size("96x160"), parse_size("full")
    ((96, 160), None)
    """
    if text.strip().lower() == "full":
        return None
    parts = text.lower().split("x")
    try:
        h, w = (int(p) for p in parts)
    except ValueError:
        raise InputError(f"--label-size {text!r}: expected HxW (e.g. 96x160) or 'full'") from None
    if not (1 <= h <= MAX_LABEL_SIDE and 1 <= w <= MAX_LABEL_SIDE):
        raise InputError(f"--label-size {text!r}: both sides must lie in 1-{MAX_LABEL_SIDE} pixels")
    return h, w


# --------------------------------------------------------------------------- to the label size


def _weighted_resize(values: np.ndarray, valid: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Valid-weighted area resampling of (H, W) or (H, W, C) ``values`` to ``size`` = (h, w)."""
    import cv2

    h, w = size
    den = cv2.resize(valid.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    mask = valid[..., None] if values.ndim == 3 else valid
    num = cv2.resize(np.where(mask, values, 0).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    ok = den >= 0.5
    out = num / (np.maximum(den, 1e-6)[..., None] if values.ndim == 3 else np.maximum(den, 1e-6))
    out[~ok] = 0
    return out.astype(np.float32), ok


def resize_flow(flow: np.ndarray, valid: np.ndarray, size: tuple[int, int] | None) -> tuple[np.ndarray, np.ndarray]:
    """Flow (H, W, 2) in pixels and valid (H, W) -> flow (h, w, 2) in pixels of the (h, w) grid."""
    H, W = flow.shape[:2]
    if size is None or tuple(size) == (H, W):
        return flow, valid
    out, ok = _weighted_resize(flow, valid, size)
    out[..., 0] *= size[1] / W
    out[..., 1] *= size[0] / H
    return out, ok


def resize_depth(depth: np.ndarray, valid: np.ndarray, size: tuple[int, int] | None) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) in metres and valid (H, W) -> (h, w), still metres."""
    if size is None or tuple(size) == depth.shape[:2]:
        return depth, valid
    return _weighted_resize(depth, valid, size)


def resize_mask(mask: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """Class ids (H, W) -> (h, w) by the source pixel under each output pixel centre."""
    from ...data.augment import FULL, warp_nearest

    if size is None or tuple(size) == mask.shape[:2]:
        return mask
    return warp_nearest(mask, FULL, tuple(size))


# --------------------------------------------------------------------------- the driver


def _record(labeller: Labeller, size: tuple[int, int] | None) -> dict[str, Any]:
    return {**labeller.record(), "label_size": None if size is None else list(size)}


def _same(a: dict[str, Any], b: dict[str, Any]) -> bool:
    keys = ("labeller", "weights_sha256", "label_size")
    return all(a.get(k) == b.get(k) for k in keys)


def _count(task: str, n: int) -> int:
    return n - 1 if task == "flow" else n


class _Job:
    """One (sequence, task): its folders, its record and (after :meth:`scan`) the files still to write."""

    def __init__(self, info: Any, task: str, record: dict[str, Any]):
        self.info, self.task, self.record = info, task, record
        self.final = info.paths.dir / FOLDERS[task]
        self.scratch = info.paths.dir / TMP_DIR / FOLDERS[task]
        self.marker = info.paths.dir / TMP_DIR / f"{FOLDERS[task]}.json"
        self.total = _count(task, info.num_frames)
        self.todo: list[int] = []

    def path(self, k: int) -> Path:
        from ...layout import frame_name

        return self.scratch / frame_name(k)

    def scan(self) -> None:
        """Files already in the scratch folder (each written atomically: complete) are kept."""
        self.todo = [k for k in range(self.total) if not self.path(k).is_file()]


def _meta(info: Any) -> dict[str, Any]:
    from ...layout import read_meta

    return read_meta(info.paths.meta) if info.paths.meta.is_file() else {}


def _set_meta(info: Any, task: str, entry: dict[str, Any]) -> None:
    from ...layout import write_meta

    meta = _meta(info)
    aux = meta.get("aux_labels")
    meta["aux_labels"] = {**(aux if isinstance(aux, dict) else {}), task: entry}
    write_meta(info.paths.meta, meta)


def _prepare(info: Any, task: str, record: dict[str, Any], summary: AuxSummary) -> _Job | None:
    """The job of ``task`` on sequence ``info``, or None when there is nothing to do."""
    folder = info.paths.dir / FOLDERS[task]
    entry = (_meta(info).get("aux_labels") or {}).get(task)
    if folder.exists():
        if not isinstance(entry, dict):
            summary.foreign.append((info.seq, task))  # not ours (exact labels): kept
            return None
        if not _same(entry, record):
            raise InputError(f"sequence {info.seq}: {FOLDERS[task]}/ holds labels of {entry.get('labeller')} "
                             f"({entry.get('weights_sha256') or 'no weights'}, size {entry.get('label_size')}); "
                             f"remove that folder to label it with {record['labeller']}", folder)
        if not entry.get("complete"):  # killed between the rename and the meta update
            _set_meta(info, task, {**entry, "complete": True})
        summary.reused[task] = summary.reused.get(task, 0) + int(entry.get("files", 0))
        return None
    job = _Job(info, task, record)
    if job.marker.is_file():
        old = read_json(job.marker, "auxiliary-label record", expect=dict)
        if not _same(old, record):
            shutil.rmtree(job.scratch, ignore_errors=True)  # our own scratch of another labeller
    elif job.scratch.exists():
        shutil.rmtree(job.scratch)  # files without their record: of no known labeller
    write_json_atomic(job.marker, record)
    job.scan()
    summary.reused[task] = summary.reused.get(task, 0) + job.total - len(job.todo)
    return job


def _finish(job: _Job) -> None:
    """Move a complete scratch folder into place and record it in meta.json."""
    entry = {**job.record, "files": job.total, "complete": False}
    job.scratch.mkdir(parents=True, exist_ok=True)  # a one-frame sequence has no flow file
    _set_meta(job.info, job.task, entry)  # ours before the folder appears: a kill in between resumes
    os.replace(job.scratch, job.final)
    _set_meta(job.info, job.task, {**entry, "complete": True})
    job.marker.unlink(missing_ok=True)
    try:
        job.marker.parent.rmdir()
    except OSError:
        pass  # other tasks' scratch still there


def _frames(info: Any, idx: Sequence[int]) -> np.ndarray:
    from ...layout import read_image

    imgs = [read_image(info.frame_path(k)) for k in idx]
    shapes = {im.shape for im in imgs}
    if len(shapes) > 1:
        raise InputError(f"sequence {info.seq}: frames differ in size ({sorted(shapes)})", info.paths.image_dir)
    return np.stack(imgs)


def _run_batch(job: _Job, labeller: Any, ks: list[int], size: tuple[int, int] | None) -> None:
    from ...layout import write_depth, write_flow, write_mask

    info = job.info
    if job.task == "flow":
        frames = _frames(info, sorted(set(ks) | {k + 1 for k in ks}))
        first = min(ks)
        im1 = frames[[k - first for k in ks]]
        im2 = frames[[k + 1 - first for k in ks]]
        flow, valid = labeller.flow(im1, im2)
        for b, k in enumerate(ks):
            f, v = resize_flow(flow[b], valid[b], size)
            write_flow(job.path(k), f, v)
        return
    frames = _frames(info, ks)
    if job.task == "seg":
        masks = labeller.masks(frames)
        for b, k in enumerate(ks):
            write_mask(job.path(k), resize_mask(masks[b], size))
        return
    depth, valid = labeller.depth(frames)
    for b, k in enumerate(ks):
        d, v = resize_depth(depth[b], valid[b], size)
        write_depth(job.path(k), np.where(v, d, 0.0))


def label_aux(root: str | Path, labellers: dict[str, Labeller], seqs: Sequence[str] | None = None,
              label_size: tuple[int, int] | None = (96, 160), batch_size: int = 4,
              progress: bool = True) -> AuxSummary:
    """Write the auxiliary labels of ``labellers`` (task -> labeller; tasks ``seg``, ``flow``,
    ``depth``) for every frame of ``root``'s sequences at ``label_size`` (h, w) (None: each
    frame's own size), ``batch_size`` frames (or pairs) per labeller call. Resumable; see the
    module docstring. ``<root>/pseudo/aux.json`` records the labellers and what they wrote."""
    from tqdm import tqdm

    from ...layout import list_sequences, read_sequence

    root = Path(root)
    unknown = [t for t in labellers if t not in FOLDERS]
    if unknown:
        raise InputError(f"unknown auxiliary task(s) {unknown}; choose from {list(ORDER)}")
    if not labellers:
        raise InputError("no auxiliary task given (seg, flow, depth)")
    if batch_size < 1:
        raise InputError(f"batch_size must be at least 1, got {batch_size}")
    names = list(seqs) if seqs else list_sequences(root)
    infos = [read_sequence(root, s) for s in names]  # every sequence checked before anything is written
    tasks = [t for t in ORDER if t in labellers]
    records = {t: _record(labellers[t], label_size) for t in tasks}
    summary = AuxSummary(sequences=len(infos), label_size=label_size)
    jobs = [j for info in infos for t in tasks if (j := _prepare(info, t, records[t], summary)) is not None]
    bar = tqdm(total=sum(len(j.todo) for j in jobs), unit="frame", desc="aux labels", disable=not progress)
    try:
        for job in jobs:
            bar.set_postfix_str(f"{job.info.seq} {job.task}", refresh=False)
            for s in range(0, len(job.todo), batch_size):
                ks = job.todo[s : s + batch_size]
                _run_batch(job, labellers[job.task], ks, label_size)
                summary.written[job.task] = summary.written.get(job.task, 0) + len(ks)
                bar.update(len(ks))
            _finish(job)
    finally:
        bar.close()
    pool = root / "pseudo" / "aux.json"
    old = read_json(pool, "auxiliary-label summary", expect=dict) if pool.is_file() else {}
    for t in tasks:
        prev = old.get(t) if isinstance(old.get(t), dict) else {}
        done = {i.seq for i in infos if (i.seq, t) not in summary.foreign}
        if _same(prev, records[t]):
            done |= set(prev.get("sequences", []))
        old[t] = {**records[t], "sequences": sorted(done)}
    write_json_atomic(pool, old)
    return summary
