"""Sequences to render as a list of jobs, and rendering them (in worker processes): the fixed
synthetic data recipes of ``xvo demo``, the encoder's flow pre-training, the recipe experiment and
the learning benchmark."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class SequenceJob:
    """One sequence to render: a name, the preset, frames, seed and an optional trajectory."""

    name: str
    preset: str
    frames: int | None
    seed: int
    trajectory: np.ndarray | None = None
    """(N, 4, 4) camera-to-world poses to drive along (None: a procedural drive)."""
    focal_scale: float = 1.0
    traffic_scale: float = 1.0
    """Moving traffic (vehicles, pedestrians) relative to the preset's."""
    crossings_per_km: float | None = None
    """Intersections along the trajectory per km (None: the generator's original rule)."""
    texture: float = 0.0
    """Contrast of the fine surface detail (``xvo.synth.presets.SceneSettings.texture``)."""
    street: str = "avenue"
    """The road's cross-section (``xvo.synth.presets.CROSS_SECTIONS``)."""


def procedural_jobs(prefix: str, count: int, frames: int, seed: int, preset: str = "kitti",
                    focal_scale: float = 1.0) -> list[SequenceJob]:
    """``count`` procedural drives named ``<prefix>NN`` (seeds derived from ``seed``)."""
    from .generate import sequence_seed

    return [SequenceJob(f"{prefix}{i:02d}", preset, frames, sequence_seed(seed, i), None, focal_scale)
            for i in range(count)]


def render_jobs(jobs: Sequence[SequenceJob], root: str | Path, scale: float, workers: int = 1,
                progress: bool = True, audio: bool = False) -> list[str]:
    """Render (or reuse: complete sequences are skipped) every job into ``root``; returns the names."""
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    from .generate import generate_sequence

    root = Path(root)
    kwargs = {"audio": audio}
    bar = tqdm(total=len(jobs), unit="seq", desc=f"rendering {root.name}", disable=not progress)
    if workers <= 1:
        for j in jobs:
            generate_sequence(j.preset, j.frames, scale, j.seed, root, j.name, j.trajectory,
                              focal_scale=j.focal_scale, traffic_scale=j.traffic_scale,
                              crossings_per_km=j.crossings_per_km, texture=j.texture, street=j.street, **kwargs)
            bar.update(1)
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
            futures = [ex.submit(generate_sequence, j.preset, j.frames, scale, j.seed, root, j.name,
                                 j.trajectory, focal_scale=j.focal_scale, traffic_scale=j.traffic_scale,
                                 crossings_per_km=j.crossings_per_km, texture=j.texture,
                                 street=j.street, **kwargs) for j in jobs]
            for f in futures:
                f.result()
                bar.update(1)
    bar.close()
    return [j.name for j in jobs]


__all__ = ["SequenceJob", "procedural_jobs", "render_jobs"]
