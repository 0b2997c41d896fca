"""Synthetic trajectories for the evaluation tests (real ones come from ../shared/data)."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from xvo.geometry import euler_to_rotation, integrate_relative, make_pose, so3_exp

REPO = Path(__file__).resolve().parents[2]


def straight_line(n: int = 301, step: float = 1.0) -> np.ndarray:
    """(n, 4, 4) poses moving ``step`` metres along the camera's z axis per frame."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = np.arange(n) * step
    return T


def curvy(n: int = 700, step: float = 1.2, seed: int = 0) -> np.ndarray:
    """A smooth driving-like path: forward motion with slowly varying yaw and a little pitch."""
    rng = np.random.default_rng(seed)
    k = np.arange(n - 1)
    angles = np.stack(
        [0.2 * np.sin(k / 37.0), 2.0 * np.sin(k / 53.0) + rng.normal(0, 0.2, n - 1), 0.05 * np.cos(k / 11.0)], 1
    )
    rel = make_pose(euler_to_rotation(angles, degrees=True), np.tile([0.0, 0.0, step], (n - 1, 1)))
    rel[:, :3, 3] *= 1.0 + 0.3 * np.sin(k / 29.0)[:, None]
    return integrate_relative(rel)


def noisy(gt: np.ndarray, seed: int = 1, rot_deg: float = 0.1, trans: float = 0.02, scale: float = 0.03) -> np.ndarray:
    """gt with noise on every relative pose, re-integrated (a drifting estimate)."""
    rng = np.random.default_rng(seed)
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    n = len(rel)
    rel = rel @ make_pose(so3_exp(rng.normal(0, np.radians(rot_deg), (n, 3))), rng.normal(0, trans, (n, 3)))
    rel[:, :3, 3] *= 1.0 + rng.normal(0, scale, (n, 1))
    return integrate_relative(rel, gt[0])


@pytest.fixture(scope="session")
def traj() -> SimpleNamespace:
    """The trajectory builders above: traj.straight_line, traj.curvy, traj.noisy."""
    return SimpleNamespace(straight_line=straight_line, curvy=curvy, noisy=noisy)


@pytest.fixture(scope="session")
def bench():
    """benchmarks/evaluate.py as a module: its kitti-odom-eval-style reference loops."""
    spec = importlib.util.spec_from_file_location("bench_evaluate", REPO / "benchmarks" / "evaluate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def real(shared_data):
    """A file under ../shared/data, or skip naming it."""

    def get(relative: str):
        p = shared_data / relative
        if not p.exists():
            pytest.skip(f"real data file not found: {p}")
        return p

    return get
