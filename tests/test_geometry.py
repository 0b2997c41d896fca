"""SO(3)/SE(3) helpers: round trips and agreement with scipy.spatial.transform, NumPy and torch."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from xvo import geometry as g

DTYPES = [np.float32, np.float64]


def _tol(dtype) -> float:
    return 2e-5 if dtype == np.float32 else 1e-12


def _random_rotations(n: int, seed: int = 0) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_matrix()


def _backend(x: np.ndarray, backend: str):
    return torch.from_numpy(x) if backend == "torch" else x


def _np(x) -> np.ndarray:
    return x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", [(), (1,), (7,), (2, 3)])
def test_euler_matches_scipy_zyx(backend, dtype, batch):
    rng = np.random.default_rng(1)
    angles = rng.uniform(-85, 85, (*batch, 3)).astype(dtype)
    R = _np(g.euler_to_rotation(_backend(angles, backend), degrees=True))
    ref = Rotation.from_euler("ZYX", angles.reshape(-1, 3)[:, ::-1].astype(np.float64), degrees=True)
    assert R.shape == (*batch, 3, 3) and R.dtype == dtype
    np.testing.assert_allclose(R.reshape(-1, 3, 3), ref.as_matrix(), atol=_tol(dtype) * 10)
    back = _np(g.rotation_to_euler(_backend(R, backend), degrees=True))
    np.testing.assert_allclose(back, angles, atol=2e-3 if dtype == np.float32 else 1e-9)


def test_euler_is_rz_ry_rx():
    x, y, z = 0.1, -0.2, 0.3
    Rx = Rotation.from_euler("x", x).as_matrix()
    Ry = Rotation.from_euler("y", y).as_matrix()
    Rz = Rotation.from_euler("z", z).as_matrix()
    np.testing.assert_allclose(g.euler_to_rotation(np.array([x, y, z])), Rz @ Ry @ Rx, atol=1e-15)


def test_euler_gimbal_lock_round_trips_the_rotation():
    R = g.euler_to_rotation(np.array([[30.0, 90.0, 0.0], [10.0, -90.0, 0.0]]), degrees=True)
    e = g.rotation_to_euler(R, degrees=True)
    assert np.all(np.isfinite(e))
    np.testing.assert_allclose(g.euler_to_rotation(e, degrees=True), R, atol=1e-7)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_quaternion_round_trip_and_scipy(backend, dtype):
    R = _random_rotations(200, seed=3).astype(dtype)
    # include the identity and half-turns, where naive formulas divide by zero
    R = np.concatenate([R, np.eye(3, dtype=dtype)[None], np.diag([1, -1, -1]).astype(dtype)[None],
                        np.diag([-1, 1, -1]).astype(dtype)[None], np.diag([-1, -1, 1]).astype(dtype)[None]])
    q = _np(g.rotation_to_quaternion(_backend(R, backend)))
    ref = Rotation.from_matrix(R.astype(np.float64)).as_quat()
    ref *= np.where(ref[:, 3:] < 0, -1, 1)
    # where w = 0 the sign is ambiguous: compare up to sign
    sign = np.sign((q * ref).sum(1, keepdims=True))
    np.testing.assert_allclose(q * sign, ref, atol=_tol(dtype) * 10)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(_np(g.quaternion_to_rotation(_backend(q, backend))), R, atol=_tol(dtype) * 10)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_so3_exp_log_round_trip_including_small_and_near_pi(backend):
    rng = np.random.default_rng(5)
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi - 1e-3, 44), [0.0, 1e-9, 1e-5, np.pi - 1e-6, np.pi - 1e-4, 3.0]])
    w = axes * angles[:, None]
    R = _np(g.so3_exp(_backend(w, backend)))
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    w2 = _np(g.so3_log(_backend(R, backend)))
    np.testing.assert_allclose(w2, w, atol=1e-7)
    np.testing.assert_allclose(_np(g.rotation_angle(_backend(R, backend))), angles, atol=2e-7)


def test_skew_is_cross_product():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 10, 3))
    np.testing.assert_allclose((g.skew(a) @ b[..., None])[..., 0], np.cross(a, b), atol=1e-14)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_pose_inverse_relative_and_integration(backend):
    rng = np.random.default_rng(2)
    n = 257  # not a power of two: exercises the prefix scan's ragged last step
    R = _random_rotations(n, seed=7)
    t = rng.normal(size=(n, 3)) * 5
    T = _backend(g.make_pose(R, t), backend)
    eye = np.eye(4)
    np.testing.assert_allclose(_np(g.invert_pose(T) @ T), np.broadcast_to(eye, (n, 4, 4)), atol=1e-12)
    rel = g.relative_poses(T)
    assert rel.shape == (n - 1, 4, 4)
    # a plain sequential loop is the reference for the parallel prefix product
    seq = [_np(T)[0]]
    for r in _np(rel):
        seq.append(seq[-1] @ r)
    P = _np(g.integrate_relative(rel, T[0]))
    np.testing.assert_allclose(P, np.stack(seq), atol=1e-9)
    np.testing.assert_allclose(P, _np(T), atol=1e-9)
    based = _np(g.rebase(T))
    np.testing.assert_allclose(based[0], eye, atol=1e-12)
    np.testing.assert_allclose(based, _np(g.integrate_relative(rel)), atol=1e-9)


def test_integrate_single_and_empty():
    one = g.integrate_relative(np.eye(4)[None])
    assert one.shape == (2, 4, 4)
    empty = g.integrate_relative(np.zeros((0, 4, 4)))
    np.testing.assert_array_equal(empty, np.eye(4)[None])


def test_pose_vector_round_trip():
    rng = np.random.default_rng(4)
    v = np.concatenate([rng.normal(size=(20, 3)), rng.uniform(-60, 60, (20, 3))], 1)
    np.testing.assert_allclose(g.pose_to_vector(g.vector_to_pose(v)), v, atol=1e-10)


def test_mirror_pose_negates_tx_yaw_roll():
    v = np.array([[1.0, 0.2, 3.0, 4.0, 5.0, 6.0]])
    m = g.pose_to_vector(g.mirror_pose(g.vector_to_pose(v)))
    np.testing.assert_allclose(m, [[-1.0, 0.2, 3.0, 4.0, -5.0, -6.0]], atol=1e-10)


def test_project_and_orthonormality_error():
    R = _random_rotations(5)
    noisy = R + 1e-2 * np.random.default_rng(0).normal(size=R.shape)
    assert np.all(g.orthonormality_error(noisy) > 1e-3)
    P = g.project_to_so3(noisy)
    assert np.all(g.orthonormality_error(P) < 1e-12)
    np.testing.assert_allclose(np.linalg.det(P), 1.0, atol=1e-12)


def test_torch_gradients_flow_through_euler():
    a = torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: g.euler_to_rotation(x), (a,))


@pytest.mark.parametrize("backend", ["numpy", "torch"])
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", [(1,), (6,), (2, 3)])
def test_forward_backward_disagreement_is_the_gap_to_the_exact_inverse(backend, dtype, batch):
    rng = np.random.default_rng(4)
    n = int(np.prod(batch))
    fwd = g.make_pose(_random_rotations(n, 2), rng.normal(size=(n, 3))).reshape(*batch, 4, 4)
    exact = g.invert_pose(fwd)
    zero = _np(g.forward_backward_disagreement(_backend(fwd.astype(dtype), backend), _backend(exact.astype(dtype), backend)))
    assert zero.shape == batch and float(np.abs(zero).max()) < 100 * _tol(dtype)
    # a backward reading whose translation is off by d (in the backward frame) disagrees by |d|
    d = rng.normal(size=(*batch, 3)) * 0.3
    off = exact.copy()
    off[..., :3, 3] += d
    gap = _np(g.forward_backward_disagreement(_backend(fwd.astype(dtype), backend), _backend(off.astype(dtype), backend)))
    np.testing.assert_allclose(gap, np.linalg.norm(d, axis=-1), atol=1e3 * _tol(dtype))


@pytest.mark.parametrize("backend", ["numpy", "torch"])
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", [1, 4])
def test_rotation_flow_is_where_points_at_infinity_move(backend, dtype, batch):
    """Each pixel's ray, turned into the second camera (X2 = R^T X for a relative pose with R) and
    projected again: the flow of a point at infinity, which no translation moves."""
    R = _random_rotations(batch, seed=3)
    R = np.stack([g.so3_exp(0.05 * g.so3_log(r)) for r in R])  # driving-sized turns, a few degrees
    K = np.array([[[180.0, 0.0, 161.0], [0.0, 175.0, 46.5], [0.0, 0.0, 1.0]]]).repeat(batch, 0)
    flow = _np(g.rotation_flow(_backend(R.astype(dtype), backend), _backend(K.astype(dtype), backend), 24, 40))
    assert flow.shape == (batch, 24, 40, 2) and flow.dtype == dtype
    ys, xs = np.mgrid[0:24, 0:40].astype(np.float64)
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K[0]).T
    for b in range(batch):
        q = (1e6 * rays) @ R[b] @ K[0].T  # (R^T X)^T K^T for points 1000 km away
        expect = q[..., :2] / q[..., 2:] - np.stack([xs, ys], -1)
        np.testing.assert_allclose(flow[b], expect, atol=1e-3 if dtype == np.float32 else 1e-6)
    still = _np(g.rotation_flow(_backend(np.eye(3)[None].astype(dtype), backend), _backend(K[:1].astype(dtype), backend),
                                6, 8))
    assert np.abs(still).max() < 1e-4


def test_rotation_flow_agrees_with_the_camera_rotation_augmentation():
    """The turned second camera of :class:`xvo.data.augment.CameraRotation` over a static scene at
    infinity: its label flow is the rotation flow of the pose it gives the pair."""
    from xvo.data.augment import CameraRotation

    K = np.array([[120.0, 0.0, 79.5], [0.0, 120.0, 23.5], [0.0, 0.0, 1.0]])
    rot = CameraRotation(K, (1.5, -0.4))
    label = rot.flow(np.zeros((48, 160, 2), np.float32))
    R = rot.pose(np.eye(4))[:3, :3]
    np.testing.assert_allclose(g.rotation_flow(R[None], K[None], 48, 160)[0], label, atol=1e-3)
