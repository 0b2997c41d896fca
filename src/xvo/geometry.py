"""Rigid-body geometry on SO(3) and SE(3), batch-first, for NumPy arrays and torch tensors.

Every function accepts either a NumPy array or a torch tensor and returns the same kind,
so the evaluation code (NumPy) and the model (torch) share one implementation.
Conventions (docs/method.md, "The task"):

- camera frame x right, y down, z forward (KITTI camera); poses are camera-to-world 4x4;
- relative pose T_rel = inv(T_{i-1}) @ T_i, integration T_i = T_{i-1} @ T_rel;
- Euler angles (x, y, z) = (pitch, yaw, roll) for the KITTI camera, with
  R = Rz(z) @ Ry(y) @ Rx(x) (scipy: ``Rotation.from_euler("ZYX", [z, y, x])``);
- quaternions (x, y, z, w), scalar last, as TUM files and scipy store them.

>>> import numpy as np
>>> R = euler_to_rotation(np.array([[10.0, 20.0, 30.0]]), degrees=True)
>>> np.allclose(rotation_to_euler(R, degrees=True), [[10.0, 20.0, 30.0]])
True
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

Array = Any  # np.ndarray | torch.Tensor


def _is_torch(x: Array) -> bool:
    return type(x).__module__.startswith("torch")


def _xp(x: Array):
    """The array namespace of ``x`` (numpy or torch) without importing torch for NumPy input."""
    if _is_torch(x):
        import torch

        return torch
    return np


def _eye_like(x: Array, n: int, batch_shape: tuple[int, ...]) -> Array:
    if _is_torch(x):
        import torch

        return torch.eye(n, dtype=x.dtype, device=x.device).expand(*batch_shape, n, n).clone()
    return np.broadcast_to(np.eye(n, dtype=x.dtype), (*batch_shape, n, n)).copy()


def _transpose(x: Array) -> Array:
    return x.transpose(-1, -2) if _is_torch(x) else np.swapaxes(x, -1, -2)


def _as_float(x: Array) -> Array:
    if _is_torch(x):
        return x if x.is_floating_point() else x.double()
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


# --------------------------------------------------------------------------- SO(3)


def skew(v: Array) -> Array:
    """Cross-product matrix: (..., 3) -> (..., 3, 3) with skew(a) @ b = a x b."""
    xp = _xp(v)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = xp.zeros_like(x)
    return xp.stack(
        [xp.stack([o, -z, y], -1), xp.stack([z, o, -x], -1), xp.stack([-y, x, o], -1)], -2
    )


def euler_to_rotation(angles: Array, degrees: bool = False) -> Array:
    """Euler angles (..., 3) = (x, y, z) -> rotation matrices (..., 3, 3), R = Rz @ Ry @ Rx."""
    xp = _xp(angles)
    a = _as_float(angles)
    if degrees:
        a = a * (math.pi / 180.0)
    cx, cy, cz = xp.cos(a[..., 0]), xp.cos(a[..., 1]), xp.cos(a[..., 2])
    sx, sy, sz = xp.sin(a[..., 0]), xp.sin(a[..., 1]), xp.sin(a[..., 2])
    rows = [
        [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
        [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
        [-sy, cy * sx, cy * cx],
    ]
    return xp.stack([xp.stack(r, -1) for r in rows], -2)


def rotation_to_euler(R: Array, degrees: bool = False) -> Array:
    """Rotation matrices (..., 3, 3) -> Euler angles (..., 3) = (x, y, z), inverse of
    :func:`euler_to_rotation`. y lies in [-pi/2, pi/2]; at gimbal lock (|y| = pi/2) z = 0."""
    xp = _xp(R)
    R = _as_float(R)
    cy = xp.sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2)
    y = xp.arctan2(-R[..., 2, 0], cy)
    locked = cy < 1e-9
    x_regular = xp.arctan2(R[..., 2, 1], R[..., 2, 2])
    z_regular = xp.arctan2(R[..., 1, 0], R[..., 0, 0])
    # At gimbal lock only x - z (or x + z) is defined: put it all on x.
    x_locked = xp.arctan2(-R[..., 1, 2], R[..., 1, 1])
    x = xp.where(locked, x_locked, x_regular)
    z = xp.where(locked, xp.zeros_like(z_regular), z_regular)
    out = xp.stack([x, y, z], -1)
    return out * (180.0 / math.pi) if degrees else out


def rotation_angle(R: Array) -> Array:
    """Geodesic angle (radians) of rotations (..., 3, 3) -> (...), arccos((tr R - 1) / 2)."""
    xp = _xp(R)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    return xp.arccos(xp.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def so3_exp(omega: Array) -> Array:
    """Axis-angle vectors (..., 3) (radians) -> rotation matrices (..., 3, 3) (Rodrigues)."""
    xp = _xp(omega)
    omega = _as_float(omega)
    theta2 = (omega**2).sum(-1)
    theta = xp.sqrt(theta2)
    small = theta2 < 1e-12
    safe = xp.where(small, xp.ones_like(theta), theta)
    a = xp.where(small, 1.0 - theta2 / 6.0, xp.sin(safe) / safe)
    b = xp.where(small, 0.5 - theta2 / 24.0, (1.0 - xp.cos(safe)) / safe**2)
    K = skew(omega)
    eye = _eye_like(omega, 3, tuple(omega.shape[:-1]))
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_log(R: Array) -> Array:
    """Rotation matrices (..., 3, 3) -> axis-angle vectors (..., 3), angle in [0, pi].

    Goes through the unit quaternion, which stays accurate near 0 and near pi where the
    antisymmetric part of R vanishes."""
    xp = _xp(R)
    q = rotation_to_quaternion(R)
    v, w = q[..., :3], q[..., 3]
    n = xp.sqrt((v**2).sum(-1))
    theta = 2.0 * xp.arctan2(n, w)
    small = n < 1e-12
    scale = xp.where(small, 2.0 / xp.where(small, w, xp.ones_like(w)), theta / xp.where(small, xp.ones_like(n), n))
    return v * scale[..., None]


def quaternion_to_rotation(q: Array) -> Array:
    """Quaternions (..., 4) as (x, y, z, w) -> rotation matrices (..., 3, 3). Normalises q."""
    xp = _xp(q)
    q = _as_float(q)
    q = q / xp.sqrt((q**2).sum(-1))[..., None]
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return xp.stack([xp.stack(r, -1) for r in rows], -2)


def rotation_to_quaternion(R: Array) -> Array:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) as (x, y, z, w), w >= 0.

    Shepperd's method: pick the largest of w, x, y, z to divide by, so the result is
    accurate for every rotation (no division by a small number)."""
    xp = _xp(R)
    R = _as_float(R)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = xp.stack([tr, m00, m11, m22], -1)
    k = cand.argmax(-1)
    one = xp.ones_like(tr)

    def case(t, a, b, c, d):
        s = 2.0 * xp.sqrt(xp.clip(t, 1e-30, None))
        return xp.stack([a / s, b / s, c / s, d / s], -1)

    qw = case(1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1], (1 + tr) * one)
    qx = case(1 + m00 - m11 - m22, 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 2, 1] - R[..., 1, 2])
    qy = case(1 - m00 + m11 - m22, R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1], R[..., 0, 2] - R[..., 2, 0])
    qz = case(1 - m00 - m11 + m22, R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22, R[..., 1, 0] - R[..., 0, 1])
    k4 = k[..., None]
    q = xp.where(k4 == 0, qw, xp.where(k4 == 1, qx, xp.where(k4 == 2, qy, qz)))
    q = xp.where(q[..., 3:4] < 0, -q, q)
    norm = xp.sqrt((q**2).sum(-1))
    return q / norm[..., None]


def orthonormality_error(R: Array) -> Array:
    """max |R^T R - I| per matrix (..., 3, 3) -> (...); 0 for an exact rotation."""
    xp = _xp(R)
    eye = _eye_like(R, 3, tuple(R.shape[:-2]))
    d = xp.abs(_transpose(R) @ R - eye)
    return d.amax((-2, -1)) if _is_torch(R) else d.max((-2, -1))


def project_to_so3(M: Array) -> Array:
    """Nearest rotation (Frobenius) to each matrix (..., 3, 3), via SVD with det = +1."""
    xp = _xp(M)
    U, _, Vt = xp.linalg.svd(M)
    d = xp.linalg.det(U @ Vt)
    if _is_torch(M):
        D = _eye_like(M, 3, tuple(M.shape[:-2]))
        D[..., 2, 2] = d
    else:
        D = _eye_like(M, 3, M.shape[:-2])
        D[..., 2, 2] = d
    return U @ D @ Vt


# --------------------------------------------------------------------------- SE(3)


def make_pose(R: Array, t: Array) -> Array:
    """Rotation (..., 3, 3) and translation (..., 3) -> homogeneous poses (..., 4, 4)."""
    batch = tuple(R.shape[:-2])
    T = _eye_like(R, 4, batch)
    if _is_torch(R):
        T = T.to(dtype=R.dtype)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    return T


def invert_pose(T: Array) -> Array:
    """Inverse of rigid transforms (..., 4, 4), exact: [R^T | -R^T t]."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = _transpose(R)
    return make_pose(Rt, -(Rt @ t[..., None])[..., 0])


def relative_poses(T: Array) -> Array:
    """Absolute poses (N, 4, 4) -> relative poses (N-1, 4, 4), inv(T_i) @ T_{i+1}."""
    return invert_pose(T[:-1]) @ T[1:]


def forward_backward_disagreement(forward: Array, backward: Array) -> Array:
    """(..., 4, 4) predictions of pairs (a -> b) and of the same pairs reversed (b -> a) -> (...)
    metres between the forward translation and the translation of the inverted backward pose.
    A model that reads the motion right predicts the reversed pair as the inverse; how far it
    is from that is a label-free measure of how wrong this pair's reading is.

    >>> import numpy as np
    >>> fwd = make_pose(np.eye(3), np.array([0.0, 0.0, 1.0]))[None]
    >>> float(forward_backward_disagreement(fwd, invert_pose(fwd))[0])  # exactly the inverse
    0.0
    >>> round(float(forward_backward_disagreement(fwd, fwd)[0]), 6)  # reads the reversal as forward
    2.0
    """
    d = forward[..., :3, 3] - invert_pose(backward)[..., :3, 3]
    return (d * d).sum(-1) ** 0.5


def rotation_flow(R: Array, K: Array, height: int, width: int) -> Array:
    """(B, 3, 3) relative rotations (camera 1 -> camera 2, as ``T_rel[..., :3, :3]``) and (B, 3, 3)
    intrinsics -> (B, height, width, 2) the optical flow (dx, dy) in pixels that the rotation alone
    makes: pixel p moves to K R^T K^-1 p. It is the whole flow of points at infinity; a translation
    adds flow that shrinks with the depth.

    >>> import numpy as np
    >>> K = np.array([[[100.0, 0, 31.5], [0, 100, 15.5], [0, 0, 1]]])
    >>> flow = rotation_flow(euler_to_rotation(np.array([[0.0, 1.0, 0.0]]), degrees=True), K, 32, 64)
    >>> flow.shape, round(float(flow[0, 15, 31, 0]), 2)  # turning right: the centre moves left
    ((1, 32, 64, 2), -1.75)
    """
    xp = _xp(R)
    R, K = _as_float(R), _as_float(K)
    if _is_torch(R):
        ys, xs = xp.meshgrid(xp.arange(height, dtype=R.dtype, device=R.device),
                             xp.arange(width, dtype=R.dtype, device=R.device), indexing="ij")
    else:
        ys, xs = np.meshgrid(np.arange(height, dtype=R.dtype), np.arange(width, dtype=R.dtype), indexing="ij")
    p = xp.stack([xs, ys, xp.ones_like(xs)], -1)  # (H, W, 3)
    M = K @ _transpose(R) @ xp.linalg.inv(K)  # (B, 3, 3)
    q = (M[:, None, None] @ p[None, ..., None])[..., 0]  # (B, H, W, 3)
    return q[..., :2] / q[..., 2:] - p[None, ..., :2]


def integrate_relative(T_rel: Array, T0: Array | None = None) -> Array:
    """Relative poses (N-1, 4, 4) -> absolute poses (N, 4, 4), T_i = T_{i-1} @ T_rel[i-1].

    A parallel prefix product (log2 N batched matmuls) rather than a Python loop over frames.
    The first pose is ``T0`` (identity by default)."""
    xp = _xp(T_rel)
    n = T_rel.shape[0]
    eye = _eye_like(T_rel, 4, (1,))
    first = eye if T0 is None else T0[None]
    P = xp.concatenate([first, T_rel], 0)
    step = 1
    while step <= n:
        head, tail = P[:step], P[:-step] @ P[step:]
        P = xp.concatenate([head, tail], 0)
        step *= 2
    return P


def rebase(T: Array) -> Array:
    """Re-base absolute poses (N, 4, 4) so that the first is the identity: inv(T_0) @ T_i."""
    return invert_pose(T[:1]) @ T


def pose_to_vector(T: Array, degrees: bool = True) -> Array:
    """Poses (..., 4, 4) -> (..., 6) = (tx, ty, tz, ex, ey, ez), Euler as in :func:`rotation_to_euler`."""
    xp = _xp(T)
    e = rotation_to_euler(T[..., :3, :3], degrees=degrees)
    return xp.concatenate([T[..., :3, 3], e], -1)


def vector_to_pose(v: Array, degrees: bool = True) -> Array:
    """(..., 6) = (tx, ty, tz, ex, ey, ez) -> poses (..., 4, 4); inverse of :func:`pose_to_vector`."""
    return make_pose(euler_to_rotation(v[..., 3:6], degrees=degrees), v[..., :3])


MIRROR = np.diag([-1.0, 1.0, 1.0])
"""F = diag(-1, 1, 1): a horizontal image flip maps a camera motion R, t to F R F, F t."""


def mirror_pose(T: Array) -> Array:
    """Relative motion seen in horizontally flipped images: R -> F R F, t -> F t (..., 4, 4).

    In Euler terms tx, yaw (y) and roll (z) change sign."""
    xp = _xp(T)
    F4 = np.diag([-1.0, 1.0, 1.0, 1.0])
    if xp is not np:
        F4 = xp.as_tensor(F4, dtype=T.dtype, device=T.device)
    else:
        F4 = F4.astype(T.dtype)
    return F4 @ T @ F4
