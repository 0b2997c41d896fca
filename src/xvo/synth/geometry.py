"""Geometry of the synthetic camera: analytic ray casting of the road world and the exact
depth / forward flow of every pixel, vectorised in torch (appearance lives in :mod:`.render`).

Per frame: every pixel's ray (camera direction with z = 1, so the ray parameter *is* the
depth) is cast against the ground height field and against the primitives whose screen
bounding box covers it. The boxes of all visible primitives are expanded into one flat list of
(primitive, pixel) pairs, intersected in one batch per primitive kind and reduced with a
scatter-min into the depth buffer, so the cost does not grow with a Python loop over objects.

Depth is the camera z of the hit point; forward flow projects the hit point (moved with its
group's rigid motion for a moving object) into the next camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .paths import CameraPath
from .presets import SceneSettings
from .world import BOX, CYLINDER, SPHERE, World

NEAR = 0.05
FAR = 250.0  # depth and flow are labelled up to here (KITTI depth PNG tops out at 256 m)
GROUND_FAR = 3000.0  # the ground is drawn (unlabelled) up to here
INF = float("inf")


@dataclass
class CastResult:
    """The rays of one frame cast into the world (P = H * W pixels, k visible candidates)."""

    t: torch.Tensor  # (P,) float32 ray parameter = camera depth of the nearest hit, inf: none
    pid: torch.Tensor  # (P,) int64 primitive index, -1 ground, -2 sky
    d: torch.Tensor  # (P, 3) float32 ray directions in G (camera z = 1)
    o: torch.Tensor  # (3,) float32 camera centre in G
    idx: np.ndarray  # (k,) int64 candidate primitives (culled to the view), sorted by kind
    A: torch.Tensor  # (k, 3, 3) float32 camera-to-primitive rotations R_p^T R_c
    ol: torch.Tensor  # (k, 3) float32 camera centre in each candidate's frame
    Tp: np.ndarray  # (K, 4, 4) float64 primitive-to-G poses of all primitives


class Caster:
    """Ray casting and flow of one sequence's camera. ``device`` may be 'cpu' or 'cuda'."""

    def __init__(self, world: World, path: CameraPath, st: SceneSettings,
                 device: str | torch.device = "cpu"):
        self.world, self.path, self.st = world, path, st
        self.dev = torch.device(device)
        self.W, self.H = st.width, st.height
        K = np.asarray(st.K, dtype=np.float64)
        self.K = K
        f32 = dict(dtype=torch.float32, device=self.dev)
        u = torch.arange(self.W, **f32)
        v = torch.arange(self.H, **f32)
        self.xn = (u - K[0, 2]) / K[0, 0]  # (W,)
        self.yn = (v - K[1, 2]) / K[1, 1]  # (H,)
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        self.uu, self.vv = uu.reshape(-1), vv.reshape(-1)
        self.dc = torch.stack([self.xn.expand(self.H, -1).reshape(-1),
                               self.yn[:, None].expand(-1, self.W).reshape(-1),
                               torch.ones(self.H * self.W, **f32)], 1)  # (P, 3)
        self.dcT = self.dc.T.contiguous()  # (3, P)
        self.dc_norm = self.dc.norm(dim=1)  # (P,)
        w = world
        self.radius = w.prim_radius()
        self.static = w.prim_group == 0
        self.static_T = w.prim_T[self.static]  # group 0 has the identity pose
        self.static_idx = np.nonzero(self.static)[0]
        self.dyn_idx = np.nonzero(~self.static)[0]
        # OBB half extents used for screen bounds.
        h = w.prim_half.copy()
        cyl, sph = w.prim_type == CYLINDER, w.prim_type == SPHERE
        h[cyl] = np.stack([h[cyl, 0], h[cyl, 1], h[cyl, 0]], 1)
        h[sph] = h[sph, :1].repeat(3, 1)
        self.obb_half = h
        g = w.ground
        self.g_elev = torch.from_numpy(g.elev).to(self.dev)
        self.g_s = torch.from_numpy(g.s).to(self.dev)
        self.g_lat = torch.from_numpy(g.lat).to(self.dev)
        frustum = np.array([[K[0, 0], 0, K[0, 2] + 1], [-K[0, 0], 0, self.W - K[0, 2]],
                            [0, K[1, 1], K[1, 2] + 1], [0, -K[1, 1], self.H - K[1, 2]]])
        self.frustum = frustum / np.linalg.norm(frustum, axis=1, keepdims=True)
        self.prim_group_t = torch.from_numpy(w.prim_group).to(self.dev)
        self.moving_t = torch.from_numpy(w.group_moving).to(self.dev)

    def prim_poses(self, i: int) -> np.ndarray:
        """Primitive-to-G poses (K, 4, 4) at frame ``i``."""
        w = self.world
        T = np.empty((w.num_prims, 4, 4))
        T[self.static_idx] = self.static_T
        if len(self.dyn_idx):
            T[self.dyn_idx] = w.group_poses[w.prim_group[self.dyn_idx], i] @ w.prim_T[self.dyn_idx]
        return T

    def _cull(self, Tp: np.ndarray, Tc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Indices of primitives in the view and their integer screen boxes (k, 4): u0, u1, v0, v1."""
        R, o = Tc[:3, :3], Tc[:3, 3]
        c = (Tp[:, :3, 3] - o) @ R  # centres in the camera frame
        r = self.radius
        keep = (c[:, 2] + r > NEAR) & (np.linalg.norm(c, axis=1) - r < FAR)
        keep &= ((c @ self.frustum.T) > -r[:, None]).all(1)
        idx = np.nonzero(keep)[0]
        if not len(idx):
            return idx, np.zeros((0, 4), dtype=np.int64)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        Rl = R.T @ Tp[idx, :3, :3]  # primitive axes in the camera frame (k, 3, 3)
        local = signs[None, :, :] * self.obb_half[idx, None, :]  # (k, 8, 3)
        corners = c[idx, None, :] + np.einsum("kij,knj->kni", Rl, local)
        # Clip the 12 edges at the near plane so boxes reaching behind the camera bound correctly.
        a_i, b_i = _EDGES[:, 0], _EDGES[:, 1]
        za, zb = corners[:, a_i, 2], corners[:, b_i, 2]
        cross = (za - NEAR) * (zb - NEAR) < 0
        tt = np.where(cross, (NEAR - za) / np.where(cross, zb - za, 1.0), 0.0)
        clipped = corners[:, a_i] + tt[..., None] * (corners[:, b_i] - corners[:, a_i])
        pts = np.concatenate([corners, clipped], 1)
        ok = np.concatenate([corners[..., 2] >= NEAR, cross], 1)
        z = np.where(ok, pts[..., 2], 1.0)
        K = self.K
        with np.errstate(divide="ignore", invalid="ignore"):
            uu = np.where(ok, K[0, 0] * pts[..., 0] / z + K[0, 2], np.nan)
            vv = np.where(ok, K[1, 1] * pts[..., 1] / z + K[1, 2], np.nan)
        any_ok = ok.any(1)
        idx, uu, vv = idx[any_ok], uu[any_ok], vv[any_ok]
        box = np.stack([np.floor(np.nanmin(uu, 1)), np.ceil(np.nanmax(uu, 1)),
                        np.floor(np.nanmin(vv, 1)), np.ceil(np.nanmax(vv, 1))], 1)
        box[:, :2] = np.clip(box[:, :2], 0, self.W - 1)
        box[:, 2:] = np.clip(box[:, 2:], 0, self.H - 1)
        box = box.astype(np.int64)
        good = (box[:, 1] >= box[:, 0]) & (box[:, 3] >= box[:, 2])
        return idx[good], box[good]

    def _ground(self, o: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """Ray parameter (P,) of the ground hit (inf: none). o (3,) absolute, d (P, 3) in G."""
        g = self.world.ground
        dy = d[:, 1]
        if g.flat is not None:
            t = (g.flat - o[1]) / dy
            return torch.where((dy > 1e-7) & (t > NEAR), t, torch.full_like(t, INF)).clamp(max=INF)
        # Height field: march on a geometric ladder of ray parameters (only rays that are not
        # clearly skyward), then refine the first bracket by bisection and regula falsi.
        out = torch.full_like(dy, INF)
        cand = _nonzero(dy > -0.08)
        if not len(cand):
            return out
        dc = d.index_select(0, cand)
        n = len(cand)

        def f(tv: torch.Tensor) -> torch.Tensor:  # > 0: below the ground (y is down)
            p = o + tv[:, None] * dc
            return p[:, 1] - self._lookup(self.g_elev, p[:, 0], p[:, 2])

        ts = torch.logspace(math.log10(0.3), math.log10(GROUND_FAR), 28, device=self.dev)
        lo = torch.zeros(n, device=self.dev)
        hi = torch.full((n,), INF, device=self.dev)
        f_lo = f(ts[0].expand(n))
        first_below = f_lo >= 0
        lo = ts[0].expand(n).clone()
        for k in range(1, len(ts)):
            fk = f(ts[k].expand(n))
            new = (fk >= 0) & torch.isinf(hi)
            hi = torch.where(new, ts[k].expand(n), hi)
            still = torch.isinf(hi)
            lo = torch.where(still, ts[k].expand(n), lo)
        found = torch.isfinite(hi) & ~first_below
        a, b = lo, torch.where(found, hi, lo)
        for _ in range(7):
            m = 0.5 * (a + b)
            below = f(m) >= 0
            b = torch.where(below, m, b)
            a = torch.where(below, a, m)
        fa, fb = f(a), f(b)
        for _ in range(2):  # regula falsi: converges fast on the now-small, smooth bracket
            m = a - fa * (b - a) / torch.where((fb - fa).abs() > 1e-12, fb - fa, torch.ones_like(fa))
            m = torch.minimum(torch.maximum(m, a), b)
            fm = f(m)
            below = fm >= 0
            b, fb = torch.where(below, m, b), torch.where(below, fm, fb)
            a, fa = torch.where(below, a, m), torch.where(below, fa, fm)
        tt = torch.where(fb.abs() < fa.abs(), b, a)
        out.index_copy_(0, cand, torch.where(found & (tt > NEAR), tt, torch.full_like(tt, INF)))
        return out

    def _lookup(self, grid: torch.Tensor, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        g = self.world.ground
        nz, nx = grid.shape
        fx = ((x - g.x0) / g.cell).clamp(0, nx - 1.001)
        fz = ((z - g.z0) / g.cell).clamp(0, nz - 1.001)
        ix, iz = fx.floor().long(), fz.floor().long()
        ax, az = fx - ix, fz - iz
        flat = grid.reshape(-1)
        i00 = iz * nx + ix
        v00, v01 = flat.index_select(0, i00), flat.index_select(0, i00 + 1)
        v10, v11 = flat.index_select(0, i00 + nx), flat.index_select(0, i00 + (nx + 1))
        return (v00 * (1 - ax) + v01 * ax) * (1 - az) + (v10 * (1 - ax) + v11 * ax) * az

    def cast(self, i: int) -> CastResult:
        """Cast all rays of frame ``i``: the depth buffer, primitive ids and the per-primitive
        frames of the visible primitives (:class:`CastResult`)."""
        Tc = self.path.poses_g[i]
        Tp = self.prim_poses(i)
        idx, box = self._cull(Tp, Tc)
        R = Tc[:3, :3]
        o = Tc[:3, 3]
        f32 = dict(dtype=torch.float32, device=self.dev)
        d, o_t = self.rays(i)  # (P, 3) ray directions in G (camera z = 1), (3,)
        t_buf = self._ground(o_t, d)
        P = self.H * self.W
        pid = torch.full((P,), -1, dtype=torch.int64, device=self.dev)
        pid[torch.isinf(t_buf)] = -2
        # Candidate primitives, sorted by kind: local ray origin and camera->local rotation.
        order = np.argsort(self.world.prim_type[idx], kind="stable")
        idx, box = idx[order], box[order]
        A = np.einsum("kji,jl->kil", Tp[idx, :3, :3], R)  # R_p^T R_c  (k, 3, 3)
        ol = np.einsum("kji,kj->ki", Tp[idx, :3, :3], o[None] - Tp[idx, :3, 3])  # (k, 3)
        A_t, ol_t = torch.tensor(A, **f32), torch.tensor(ol, **f32)
        if len(idx):
            pix_np, areas, start = _box_pairs(box, self.W)
            pix = torch.from_numpy(pix_np).to(self.dev)
            k_of = torch.from_numpy(np.repeat(np.arange(len(idx)), areas)).to(self.dev)
            idx_t = torch.from_numpy(idx).to(self.dev)
            # Per-pair frames as rows (15, n) so that each component is a contiguous vector.
            params = np.concatenate([A.reshape(-1, 9), ol, self.world.prim_half[idx]], 1).astype(np.float32)
            pk = torch.from_numpy(np.repeat(params.T, areas, axis=1)).to(self.dev)
            xn, yn = self.dcT[0].index_select(0, pix), self.dcT[1].index_select(0, pix)
            dl = torch.stack([torch.addcmul(torch.addcmul(pk[3 * j + 2], pk[3 * j], xn), pk[3 * j + 1], yn)
                              for j in range(3)])  # (3, n) local ray directions
            olk, half = pk[9:12], pk[12:15]
            kinds = self.world.prim_type[idx]
            t_el = torch.empty_like(xn)
            for kind, fn in ((BOX, _hit_box), (CYLINDER, _hit_cylinder), (SPHERE, _hit_sphere)):
                ks = np.nonzero(kinds == kind)[0]
                if not len(ks):
                    continue
                sl = slice(int(start[ks[0]]), int(start[ks[-1]] + areas[ks[-1]]))
                t_el[sl] = fn(olk[:, sl].T, dl[:, sl].T, half[:, sl].T)
            t_buf = t_buf.scatter_reduce(0, pix, t_el, reduce="amin", include_self=True)
            # The nearest hit wins; ties go to the lowest candidate (deterministic). Candidate
            # numbers as float32 (exact below 2^24) with losers pushed past ``big``: cheaper
            # on the CPU than a masked int64 select.
            big = 2.0**25
            lose = (t_el > t_buf.index_select(0, pix)) | (t_el == INF)
            k_key = k_of.to(torch.float32) + lose * big
            cand = torch.full((P,), 2 * big, dtype=torch.float32, device=self.dev)
            cand = cand.scatter_reduce(0, pix, k_key, reduce="amin", include_self=True)
            hit = cand < big
            pid = torch.where(hit, idx_t.index_select(0, cand.clamp(max=len(idx) - 1).long()), pid)
        return CastResult(t=t_buf, pid=pid, d=d, o=o_t, idx=idx, A=A_t, ol=ol_t, Tp=Tp)

    def rays(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The rays of :meth:`cast` of frame ``i``: directions d (P, 3) in G and the origin (3,)."""
        f32 = dict(dtype=torch.float32, device=self.dev)
        Tc = self.path.poses_g[i]
        return self.dc @ torch.tensor(Tc[:3, :3], **f32).T, torch.tensor(Tc[:3, 3], **f32)

    def _flow(self, i: int, t: torch.Tensor, d: torch.Tensor, o: torch.Tensor, group: torch.Tensor,
              moving: torch.Tensor, labelled: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Forward flow (P, 2) to frame ``i + 1`` of the hits at ray parameter ``t`` (P,) along
        ``d`` (P, 3) from ``o`` (3,), with each pixel's ``group`` (P,) int64, ``moving`` and
        ``labelled`` (P,) bool masks; and its validity (P,) bool."""
        f32 = dict(dtype=torch.float32, device=self.dev)
        T1 = self.path.poses_g[i + 1]
        X = o + t.clamp(max=FAR)[:, None] * d  # hit points in G (P, 3)
        # Moving groups: X' = M X with M = T_g(i+1) inv(T_g(i)), one matrix per group.
        gp = self.world.group_poses
        M = gp[:, i + 1] @ np.linalg.inv(gp[:, i])
        # Work relative to the next camera centre to keep float32 precise.
        o1 = T1[:3, 3]
        Mr = torch.tensor(M[:, :3, :3], **f32)
        Mt = torch.tensor(M[:, :3, 3] - o1, **f32)
        Xn = X - torch.tensor(o1, **f32)
        mv = _nonzero(moving)
        if len(mv):
            g = group.index_select(0, mv)
            Xm = torch.einsum("pij,pj->pi", Mr.index_select(0, g), X.index_select(0, mv)) + Mt.index_select(0, g)
            Xn.index_copy_(0, mv, Xm)
        R1 = torch.tensor(T1[:3, :3], **f32)
        Xc = Xn @ R1  # next-camera frame
        K = self.K
        z = Xc[:, 2]
        ok = labelled & (z > NEAR)
        zs = torch.where(ok, z, torch.ones_like(z))
        u1 = K[0, 0] * Xc[:, 0] / zs + K[0, 2]
        v1 = K[1, 1] * Xc[:, 1] / zs + K[1, 2]
        fl = torch.stack([u1 - self.uu, v1 - self.vv], 1)
        fl = torch.where(ok[:, None], fl, torch.zeros_like(fl))
        return fl, ok


_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7],
                   [0, 4], [1, 5], [2, 6], [3, 7]])


def _nonzero(mask: torch.Tensor) -> torch.Tensor:
    """Indices (n,) int64 of the True entries of a 1-D bool ``mask``; on the CPU through NumPy,
    about 10x faster than torch.nonzero there."""
    if mask.device.type == "cpu":
        return torch.from_numpy(np.flatnonzero(mask.numpy()))
    return torch.nonzero(mask).squeeze(1)


def _box_pairs(box: np.ndarray, W: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One (primitive, pixel) pair per pixel of every screen box (k, 4) = (x0, x1, y0, y1) of an
    image ``W`` wide: the pixels of all pairs (flat, primitive by primitive), each box's area and
    its first pair. The integer bookkeeping runs on (primitive, row) segments: each is a run of
    consecutive pixel indices, so one repeat gives every pair's pixel."""
    widths = box[:, 1] - box[:, 0] + 1
    heights = box[:, 3] - box[:, 2] + 1
    areas = widths * heights
    start = np.cumsum(areas) - areas
    seg_k = np.repeat(np.arange(len(box)), heights)
    seg_row = np.arange(len(seg_k)) - np.repeat(np.cumsum(heights) - heights, heights)
    seg_w = widths[seg_k]
    seg_pix = (box[seg_k, 2] + seg_row) * W + box[seg_k, 0]  # first pixel of the run
    seg_off = np.cumsum(seg_w) - seg_w  # first pair of the run
    return np.repeat(seg_pix - seg_off, seg_w) + np.arange(int(areas.sum())), areas, start


def _hit_box(o: torch.Tensor, d: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """Ray parameter of the entry into boxes |x| <= h (slab test); inf on a miss. (n, 3) each
    (column-wise, so views of (3, n) tensors run on contiguous components)."""
    tmin = tmax = None
    for j in range(3):
        dj = d[:, j]
        inv = 1.0 / dj.abs().clamp(min=1e-12).copysign(dj)  # avoid 0 * inf on parallel rays
        t1 = (-h[:, j] - o[:, j]) * inv
        t2 = (h[:, j] - o[:, j]) * inv
        lo, hi = torch.minimum(t1, t2), torch.maximum(t1, t2)
        tmin = lo if tmin is None else torch.maximum(tmin, lo)
        tmax = hi if tmax is None else torch.minimum(tmax, hi)
    ok = (tmax >= tmin) & (tmin > NEAR)
    return torch.where(ok, tmin, torch.full_like(tmin, INF))


def _hit_cylinder(o: torch.Tensor, d: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """Closed cylinders along local y (radius h[:, 0], half height h[:, 1])."""
    r, hh = h[:, 0], h[:, 1]
    a = d[:, 0] ** 2 + d[:, 2] ** 2
    b = 2 * (o[:, 0] * d[:, 0] + o[:, 2] * d[:, 2])
    cc = o[:, 0] ** 2 + o[:, 2] ** 2 - r * r
    disc = b * b - 4 * a * cc
    sq = disc.clamp(min=0).sqrt()
    t_side = (-b - sq) / (2 * a).clamp(min=1e-12)
    y = o[:, 1] + t_side * d[:, 1]
    side_ok = (disc >= 0) & (a > 1e-12) & (y.abs() <= hh) & (t_side > NEAR)
    t_side = torch.where(side_ok, t_side, torch.full_like(t_side, INF))
    dy = torch.where(d[:, 1].abs() < 1e-12, torch.full_like(d[:, 1], 1e-12), d[:, 1])
    t_cap = torch.minimum((-hh - o[:, 1]) / dy, (hh - o[:, 1]) / dy)
    px, pz = o[:, 0] + t_cap * d[:, 0], o[:, 2] + t_cap * d[:, 2]
    cap_ok = (px * px + pz * pz <= r * r) & (t_cap > NEAR)
    t_cap = torch.where(cap_ok, t_cap, torch.full_like(t_cap, INF))
    return torch.minimum(t_side, t_cap)


def _hit_sphere(o: torch.Tensor, d: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    r = h[:, 0]
    ox, oy, oz, dx, dy, dz = o[:, 0], o[:, 1], o[:, 2], d[:, 0], d[:, 1], d[:, 2]
    a = dx * dx + dy * dy + dz * dz
    b = 2 * (ox * dx + oy * dy + oz * dz)
    cc = ox * ox + oy * oy + oz * oz - r * r
    disc = b * b - 4 * a * cc
    t = (-b - disc.clamp(min=0).sqrt()) / (2 * a)
    return torch.where((disc >= 0) & (t > NEAR), t, torch.full_like(t, INF))
