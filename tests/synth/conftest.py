"""Tiny synthetic scenes shared by the synth tests (built once per session)."""

from __future__ import annotations

import numpy as np
import pytest


def reproject_static(depth: np.ndarray, K: np.ndarray, T_rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flow (H, W, 2) of a static world seen with depth (H, W) from a camera moving by T_rel
    (camera i+1 in camera i), and the depth (H, W) of each point in the next camera."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    X = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)
    inv = np.linalg.inv(T_rel)
    Xn = X @ inv[:3, :3].T + inv[:3, 3]
    z = Xn[..., 2]
    zs = np.where(np.abs(z) > 1e-9, z, 1e-9)
    u1 = K[0, 0] * Xn[..., 0] / zs + K[0, 2]
    v1 = K[1, 1] * Xn[..., 1] / zs + K[1, 2]
    return np.stack([u1 - u, v1 - v], -1), z


@pytest.fixture(scope="session")
def busy_scene():
    """nuScenes preset at scale 0.1 (160 x 90), daylight, no sensor effects, traffic in view."""
    from xvo.synth import build_scene

    return build_scene("nuscenes", 6, 0.1, seed=0, sensor=False, time_of_day="day", weather="clear")


@pytest.fixture(scope="session")
def busy_frames(busy_scene):
    return [busy_scene.renderer.render(i) for i in range(4)]
