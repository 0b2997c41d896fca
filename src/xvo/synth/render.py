"""Analytic ray casting of the road world with exact ground truth, vectorised in torch.

Per frame: every pixel's ray (camera direction with z = 1, so the ray parameter *is* the
depth) is cast against the ground height field and against the primitives whose screen
bounding box covers it. The boxes of all visible primitives are expanded into one flat list of
(primitive, pixel) pairs, intersected in one batch per primitive kind and reduced with a
scatter-min into the depth buffer, so the cost does not grow with a Python loop over objects.

Ground truth comes from the hit itself: depth is the camera z of the hit point; forward flow
projects the hit point (moved with its group's rigid motion for a moving object) into the next
camera; the mask holds the class of moving objects. Colours are procedural functions of the hit
point in world (static) or object (moving) coordinates and are lit without view-dependent terms
(except haze and, at night, headlights), so warping one frame by the flow reproduces the other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .paths import CARRIAGEWAY, PARKING, SIDEWALK, CameraPath
from .presets import SceneSettings
from .world import (
    BOX,
    CYLINDER,
    M_BUS,
    M_CAR,
    M_FACADE,
    M_FOLIAGE,
    M_GLASS,
    M_LAMP,
    M_POLE,
    M_SHIRT,
    M_SKIN,
    M_TROUSERS,
    M_TRUNK,
    M_TYRE,
    SPHERE,
    World,
)

NEAR = 0.05
FAR = 250.0  # depth and flow are labelled up to here (KITTI depth PNG tops out at 256 m)
GROUND_FAR = 3000.0  # the ground is drawn (unlabelled) up to here
INF = float("inf")


@dataclass
class Look:
    """Illumination and atmosphere of a sequence (linear RGB)."""

    sun_dir: np.ndarray  # (3,) towards the sun, G frame
    sun: np.ndarray
    ambient: np.ndarray
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    fog: np.ndarray
    visibility: float  # metres (haze / fog)
    exposure: float
    night: bool
    wet: bool
    lights: float  # street lamps, lit windows and vehicle lights: 0 day, 0.3 dusk, 1 night
    clouds: float

    @classmethod
    def draw(cls, st: SceneSettings, rng: np.random.Generator) -> Look:
        tod, wea = st.time_of_day, st.weather
        az = rng.uniform(0, 2 * math.pi)
        elev = {"day": rng.uniform(25, 65), "dusk": rng.uniform(3, 10), "night": 40.0}[tod]
        e, a = math.radians(elev), az
        sun_dir = np.array([math.cos(e) * math.sin(a), -math.sin(e), math.cos(e) * math.cos(a)])
        if tod == "day":
            sun, amb = np.array([1.0, 0.96, 0.88]) * 2.6, np.array([0.36, 0.42, 0.52])
            zen, hor = np.array([0.12, 0.25, 0.60]), np.array([0.55, 0.65, 0.80])
            exposure = 1.0
        elif tod == "dusk":
            sun, amb = np.array([1.0, 0.55, 0.28]) * 1.6, np.array([0.22, 0.20, 0.26])
            zen, hor = np.array([0.10, 0.12, 0.30]), np.array([0.95, 0.50, 0.25])
            exposure = 1.6
        else:
            sun, amb = np.array([0.5, 0.55, 0.7]) * 0.02, np.array([0.012, 0.014, 0.022])
            zen, hor = np.array([0.004, 0.006, 0.015]), np.array([0.03, 0.028, 0.03])
            exposure = 3.5
        clouds = rng.uniform(0.0, 0.5)
        vis = {"clear": rng.uniform(1500, 4000), "overcast": rng.uniform(800, 1500),
               "rain": rng.uniform(300, 700), "fog": rng.uniform(40, 120)}[wea]
        if wea in ("overcast", "rain", "fog"):
            grey = np.full(3, {"overcast": 0.5, "rain": 0.35, "fog": 0.55}[wea]) * (0.06 if tod == "night" else 1.0)
            sun = sun * {"overcast": 0.25, "rain": 0.12, "fog": 0.15}[wea]
            amb = 0.5 * amb + 0.9 * grey
            zen, hor = grey * 0.9, grey * 1.05
            clouds = 1.0
        fog = hor.copy()
        lights = {"day": 0.0, "dusk": 0.3, "night": 1.0}[tod]
        return cls(sun_dir, sun, amb, zen, hor, fog, float(vis), exposure, tod == "night",
                   wea == "rain", lights, float(clouds))


@dataclass
class Frame:
    """One rendered frame (torch tensors on the renderer's device)."""

    linear: torch.Tensor  # (H, W, 3) linear RGB radiance before the sensor
    depth: torch.Tensor  # (H, W) metres, 0 = invalid (sky, beyond FAR)
    flow: torch.Tensor | None  # (H, W, 2) forward flow to the next frame, pixels
    flow_valid: torch.Tensor | None  # (H, W) bool
    mask: torch.Tensor  # (H, W) uint8 class ids of moving objects
    prim: torch.Tensor  # (H, W) int64 primitive index, -1 ground, -2 sky
    moving: torch.Tensor  # (H, W) bool, the pixel shows a moving object


def _noise_texture(seed: int = 12345, n: int = 256) -> torch.Tensor:
    """A periodic random texture (1, 1, n + 1, n + 1): the last row and column repeat the first,
    so bilinear sampling with align_corners wraps seamlessly."""
    g = np.random.default_rng(seed)
    a = g.random((n, n)).astype(np.float32)
    a = np.pad(a, ((0, 1), (0, 1)), mode="wrap")
    return torch.from_numpy(a)[None, None]


class Renderer:
    """Renders frames of one sequence. ``device`` may be 'cpu' or 'cuda'."""

    def __init__(self, world: World, path: CameraPath, st: SceneSettings, look: Look,
                 device: str | torch.device = "cpu"):
        self.world, self.path, self.st, self.look = world, path, st, look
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
        self._octave_cache: dict = {}
        self.tex = _noise_texture().to(self.dev)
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
        self.crossings = torch.tensor(np.asarray(w.crossings, dtype=np.float32), device=self.dev)
        self.lamps = w.lamps
        self.lamp_map = self._lamp_map() if (look.lights > 0 and len(w.lamps)) else None
        # The appearance-only ground maps as (1, C, nz, nx) images for grid_sample (several
        # times faster than the gathers of :meth:`_lookup`, which the geometry keeps).
        self.g_s_lat = torch.stack([self.g_s, self.g_lat])[None]
        self.lamp_img = None if self.lamp_map is None else self.lamp_map[None, None]
        frustum = np.array([[K[0, 0], 0, K[0, 2] + 1], [-K[0, 0], 0, self.W - K[0, 2]],
                            [0, K[1, 1], K[1, 2] + 1], [0, -K[1, 1], self.H - K[1, 2]]])
        self.frustum = frustum / np.linalg.norm(frustum, axis=1, keepdims=True)
        self.prim_group_t = torch.from_numpy(w.prim_group).to(self.dev)
        self.moving_t = torch.from_numpy(w.group_moving).to(self.dev)
        self.class_t = torch.from_numpy(w.group_class).to(self.dev)
        self.prim_mat_t = torch.from_numpy(w.prim_mat).to(self.dev)
        self.prim_color_t = torch.from_numpy(w.prim_color.astype(np.float32)).to(self.dev)
        self.prim_seed_t = torch.from_numpy(w.prim_seed).to(self.dev)
        self.prim_half_t = torch.from_numpy(w.prim_half.astype(np.float32)).to(self.dev)
        self.prim_type_t = torch.from_numpy(w.prim_type).to(self.dev)
        self.mat_rank_t = torch.from_numpy(_material_rank()).to(self.dev)
        self.prim_rank_t = self.mat_rank_t.index_select(0, self.prim_mat_t)
        # Per-primitive constants for shading: half extents, colour, seed, kind, material.
        self.prim_const = torch.from_numpy(np.concatenate([
            w.prim_half, w.prim_color, (w.prim_seed % 997)[:, None], w.prim_type[:, None], w.prim_mat[:, None],
        ], 1).astype(np.float32)).to(self.dev)
        self.prim_const_rows = self.prim_const.T.contiguous()  # (9, K)

    def _lamp_map(self) -> torch.Tensor:
        """Irradiance of the street lamps on the ground grid (nz, nx)."""
        g = self.world.ground
        nz, nx = g.elev.shape
        E = np.zeros((nz, nx), np.float32)
        r = int(np.ceil(25.0 / g.cell))
        for q in self.world.lamps:
            ix, iz = int(round((q[0] - g.x0) / g.cell)), int(round((q[2] - g.z0) / g.cell))
            x0, x1, z0, z1 = max(ix - r, 0), min(ix + r + 1, nx), max(iz - r, 0), min(iz + r + 1, nz)
            if x0 >= x1 or z0 >= z1:
                continue
            xs = g.x0 + np.arange(x0, x1) * g.cell
            zs = g.z0 + np.arange(z0, z1) * g.cell
            h = g.elev[z0:z1, x0:x1] - q[1]  # lamp height above the ground (y down)
            d2 = (xs[None, :] - q[0]) ** 2 + (zs[:, None] - q[2]) ** 2 + h**2
            E[z0:z1, x0:x1] += 25.0 * (h / np.sqrt(d2)) / (d2 + 1.0)
        return torch.from_numpy(E).to(self.dev)

    # ------------------------------------------------------------------ geometry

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

    def _sample(self, img: torch.Tensor, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Bilinear samples (C, n) of ground-grid maps ``img`` (1, C, nz, nx) at (x, z) (n,)
        each, clamped to the grid (for appearance: :meth:`_lookup` is exact to float rounding)."""
        g = self.world.ground
        nz, nx = img.shape[-2:]
        gx = (x - g.x0) * (2.0 / (g.cell * (nx - 1))) - 1.0
        gz = (z - g.z0) * (2.0 / (g.cell * (nz - 1))) - 1.0
        grid = torch.stack([gx, gz], -1).view(1, 1, -1, 2)
        out = torch.nn.functional.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=True)
        return out.view(img.shape[1], -1)

    def cast(self, i: int) -> dict[str, torch.Tensor]:
        """Cast all rays of frame ``i``: depth buffer t (P,), primitive id (P,) and the per-primitive
        frames of the visible primitives."""
        Tc = self.path.poses_g[i]
        Tp = self.prim_poses(i)
        idx, box = self._cull(Tp, Tc)
        R = Tc[:3, :3]
        o = Tc[:3, 3]
        f32 = dict(dtype=torch.float32, device=self.dev)
        Rt = torch.tensor(R, **f32)
        d = self.dc @ Rt.T  # (P, 3) ray directions in G (camera z = 1)
        o_t = torch.tensor(o, **f32)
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
            # One (primitive, pixel) pair per pixel of every screen box, as flat arrays. The
            # integer bookkeeping runs in NumPy on (primitive, row) segments: each is a run of
            # consecutive pixel indices, so one repeat gives every pair's pixel.
            widths = box[:, 1] - box[:, 0] + 1
            heights = box[:, 3] - box[:, 2] + 1
            areas = widths * heights
            start = np.cumsum(areas) - areas
            seg_k = np.repeat(np.arange(len(idx)), heights)
            seg_row = np.arange(len(seg_k)) - np.repeat(np.cumsum(heights) - heights, heights)
            seg_w = widths[seg_k]
            seg_pix = (box[seg_k, 2] + seg_row) * self.W + box[seg_k, 0]  # first pixel of the run
            seg_off = np.cumsum(seg_w) - seg_w  # first pair of the run
            pix_np = np.repeat(seg_pix - seg_off, seg_w) + np.arange(int(areas.sum()))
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
        return dict(t=t_buf, pid=pid, d=d, o=o_t, idx=idx, A=A_t, ol=ol_t, Tp=Tp)

    # ------------------------------------------------------------------ frame

    def render(self, i: int, flow: bool = True) -> Frame:
        """Render frame ``i`` with depth, mask and (for all but the last frame) flow to ``i + 1``."""
        c = self.cast(i)
        t, pid = c["t"], c["pid"]
        H, W = self.H, self.W
        is_prim = pid >= 0
        is_ground = pid == -1
        pid_c = pid.clamp(min=0)
        group = torch.where(is_prim, self.prim_group_t.index_select(0, pid_c), torch.zeros_like(pid))
        moving = is_prim & self.moving_t.index_select(0, group)
        labelled = (is_prim | is_ground) & (t <= FAR)
        depth = torch.where(labelled, t, torch.zeros_like(t))
        mask = torch.where(moving, self.class_t.index_select(0, group), torch.zeros_like(group)).to(torch.uint8)
        linear = self._shade(i, c, is_prim, is_ground)
        fr = Frame(linear.reshape(H, W, 3), depth.reshape(H, W), None, None, mask.reshape(H, W),
                   torch.where(is_prim | is_ground, pid, torch.full_like(pid, -2)).reshape(H, W),
                   moving.reshape(H, W))
        if flow:
            fr.flow, fr.flow_valid = self.frame_flow(i, fr)
        return fr

    def frame_flow(self, i: int, fr: Frame) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Forward flow (H, W, 2) to frame ``i + 1`` and its validity (H, W) of frame ``i``
        rendered as ``fr`` (e.g. with ``flow=False``, to compute the flow elsewhere): it needs
        only the frame's depth and labels. (None, None) for the last frame."""
        if i + 1 >= len(self.path.poses_g):
            return None, None
        f32 = dict(dtype=torch.float32, device=self.dev)
        Tc = self.path.poses_g[i]
        d = self.dc @ torch.tensor(Tc[:3, :3], **f32).T  # the rays of cast(i)
        o = torch.tensor(Tc[:3, 3], **f32)
        depth = fr.depth.reshape(-1)  # t on labelled pixels, 0 elsewhere (t > NEAR > 0)
        pid = fr.prim.reshape(-1)
        group = torch.where(pid >= 0, self.prim_group_t.index_select(0, pid.clamp(min=0)), torch.zeros_like(pid))
        fl, fv = self._flow(i, depth, d, o, group, fr.moving.reshape(-1), depth > 0)
        return fl.reshape(self.H, self.W, 2), fv.reshape(self.H, self.W)

    def _flow(self, i, t, d, o, group, moving, labelled):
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

    # ------------------------------------------------------------------ appearance

    def _tex(self, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Bilinear value noise in [0, 1] at texel coordinates (u, v) (256-periodic)."""
        # (u mod 256) / 128 - 1 on each coordinate; scaling by powers of two is exact, so this
        # equals the remainder form bit for bit. The coordinates are the rows of one (2, n)
        # tensor (in place: one pass per step), handed to grid_sample as a transposed
        # (1, 1, n, 2) view instead of being interleaved into a new tensor.
        uv = torch.stack([u, v]).mul_(1.0 / 256.0)
        uv = uv.sub_(uv.floor()).mul_(2.0).sub_(1.0)
        out = torch.nn.functional.grid_sample(self.tex, uv.T[None, None], mode="bilinear",
                                              padding_mode="border", align_corners=True)
        return out.view(-1)

    def _octaves(self, scales: tuple, dtype, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-octave inverse wavelength, texture offset and amplitude, each (O, 1) (cached)."""
        key = (scales, dtype, device)
        if key not in self._octave_cache:
            self._octave_cache[key] = self._make_octaves(scales, dtype, device)
        return self._octave_cache[key]

    @staticmethod
    def _make_octaves(scales: tuple, dtype, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        f32 = dict(dtype=dtype, device=device)
        inv = torch.tensor([1.0 / lam for lam in scales], **f32)[:, None]
        off = torch.tensor([37.17 * (k + 1) for k in range(len(scales))], **f32)[:, None]
        amp = torch.tensor([1.0 / (k + 1) for k in range(len(scales))], **f32)[:, None]
        return inv, off, amp / amp.sum()

    def _fbm(self, x, y, fp, scales, seed=0.0):
        """Sum of noise octaves at wavelengths ``scales`` (metres), faded out where an octave's
        wavelength is below ~3 pixel footprints (analytic anti-aliasing). Mean 0, roughly [-1, 1].
        All octaves are sampled in one batched lookup."""
        n_oct = len(scales)
        inv, off, amp = self._octaves(tuple(scales), x.dtype, x.device)
        off = off + seed
        n = self._tex((x[None] * inv + off).reshape(-1), (y[None] * inv + 1.618 * off).reshape(-1)).view(n_oct, -1)
        fade = (1.0 / (3.0 * inv * fp[None]) - 1.0).clamp(0, 1)
        return (amp * fade * (2 * n - 1)).sum(0)

    def _shade(self, i: int, c: dict, is_prim: torch.Tensor, is_ground: torch.Tensor) -> torch.Tensor:
        L = self.look
        t, o = c["t"], c["o"]
        P = t.shape[0]
        f32 = dict(dtype=torch.float32, device=self.dev)
        # Structure of arrays: one contiguous (P,) vector per component of the ray directions,
        # hit points, normals and colours ((P, 3) arrays with a stride-3 inner dimension ran
        # several times slower per element on the CPU).
        dnorm = self.dc_norm  # |d| = |dc|: d is dc rotated
        dT = torch.tensor(self.path.poses_g[i][:3, :3], **f32) @ self.dcT  # the rays d, (3, P)
        dn = [dT[k] / dnorm for k in range(3)]
        fx = float(self.K[0, 0])
        tt = t.nan_to_num(posinf=0.0)  # t is positive or inf (no hit)
        X = [o[k] + tt * dT[k] for k in range(3)]
        albedo = [torch.zeros(P, **f32) for _ in range(3)]
        emit = [torch.zeros(P, **f32) for _ in range(3)]
        normal = [torch.zeros(P, **f32), torch.full((P,), -1.0, **f32), torch.zeros(P, **f32)]

        gi = _nonzero(is_ground)
        if len(gi):
            alb = self._ground_albedo(_gather_rows(X, gi), tt.index_select(0, gi), _gather_rows(dn, gi), fx)
            for k in range(3):
                albedo[k].index_copy_(0, gi, alb[:, k])
        pi = _nonzero(is_prim)
        if len(pi):
            # Sorted by material so that each material is shaded on one slice.
            key = self.prim_rank_t.index_select(0, c["pid"].index_select(0, pi))
            if key.device.type == "cpu":  # NumPy's stable sort of small ints is a radix sort
                order = torch.from_numpy(np.argsort(key.numpy().astype(np.int16), kind="stable"))
            else:
                order = torch.argsort(key, stable=True)
            pi = pi.index_select(0, order)
            a, e, n = self._prim_albedo(c, pi, tt.index_select(0, pi), _gather_rows(dn, pi), fx)
            for k in range(3):
                albedo[k].index_copy_(0, pi, a[:, k])
                emit[k].index_copy_(0, pi, e[:, k])
                normal[k].index_copy_(0, pi, n[k])

        # Sky light (more on up-facing surfaces) and sun.
        sd = [float(v) for v in L.sun_dir]
        ndl = torch.add(torch.add(normal[0] * sd[0], normal[1], alpha=sd[1]), normal[2], alpha=sd[2]).clamp(min=0)
        w_sky = 0.6 - 0.4 * normal[1]
        hit = is_prim | is_ground
        night = self._night_lights(i, X, normal, hit) if L.lights > 0 else None
        # Haze with distance, then the sky.
        fog = 1 - torch.exp(tt * dnorm * (-1.0 / L.visibility))
        si = _nonzero(~hit)
        sky = self._sky(_gather_rows(dn, si)) if len(si) else None
        cols = []
        for k in range(3):
            light = torch.add(w_sky * float(L.ambient[k]), ndl, alpha=float(L.sun[k]))
            if night is not None:
                light = light.add_(night[k])
            col = torch.lerp(torch.addcmul(emit[k], albedo[k], light), torch.tensor(float(L.fog[k]), **f32), fog)
            if sky is not None:
                col.index_copy_(0, si, sky[k])
            cols.append(col)
        return torch.stack(cols, 1).mul_(L.exposure)

    def _sky(self, dn: torch.Tensor) -> list[torch.Tensor]:
        """Sky radiance (3 vectors (n,)) in the unit directions ``dn`` (n, 3)."""
        L = self.look
        dx, dy, dz = dn[:, 0], dn[:, 1], dn[:, 2]
        e = (-dy).clamp(min=0)
        k = 1 - torch.exp(-e * 4.0)
        col = [float(L.sky_horizon[j]) * (1 - k) + float(L.sky_zenith[j]) * k for j in range(3)]
        if not L.night:
            sd = [float(v) for v in L.sun_dir]
            cosang = torch.add(torch.add(dx * sd[0], dy, alpha=sd[1]), dz, alpha=sd[2])
            glow = torch.exp((cosang - 1) * 60.0) * 3.0 + torch.exp((cosang - 1) * 6.0) * 0.3
            f = 1 - 0.8 * min(L.clouds, 1.0)
            col = [torch.add(col[j], glow, alpha=float(L.sun[j]) * f) for j in range(3)]
        if L.clouds > 0:
            ee = e.clamp(min=0.02)
            cx, cz = dx / ee * 40.0, dz / ee * 40.0
            n = self._tex(cx / 25.0, cz / 25.0) * 0.6 + self._tex(cx / 9.0 + 50, cz / 9.0) * 0.4
            cover = ((n - (1 - L.clouds)) * 3).clamp(0, 1) * (e > 0.02).float()
            keep = 1 - cover
            for j in range(3):
                cloud = float(L.sky_horizon[j]) * 1.1 + (0.0 if L.night else 0.15)
                col[j] = torch.add(col[j] * keep, cover, alpha=cloud)
        return col

    def _night_lights(self, i, X, normal, hit) -> list[torch.Tensor] | None:
        """Irradiance (3 vectors (P,)) of the headlights and street lamps on the hit points
        ``X`` with ``normal`` (3 vectors (P,) each); None when there is none."""
        Tc = self.path.poses_g[i]
        hf = hit.to(torch.float32)
        out = None
        if self.look.night:
            hl = self._headlights(Tc, X, normal) * hf
            out = [hl * c for c in (1.0, 0.95, 0.85)]
        if self.lamp_map is not None:
            # Street lamps: a static light map over the ground grid (view-independent, so the
            # lit world stays photometrically consistent), half strength on vertical surfaces.
            e = self._sample(self.lamp_img, X[0], X[2])[0] * (0.5 + 0.5 * (-normal[1]).clamp(min=0))
            lamp = (self.look.lights * e) * hf
            lamp_col = (1.0, 0.75, 0.45)
            out = [lamp * c for c in lamp_col] if out is None else [
                torch.add(o, lamp, alpha=c) for o, c in zip(out, lamp_col, strict=True)]
        return out

    def _headlights(self, Tc: np.ndarray, X: list, normal: list) -> torch.Tensor:
        """Irradiance (P,) (white) from the ego car's headlights: a forward cone below the camera.
        ``X`` and ``normal``: 3 vectors (P,) each."""
        fwd = Tc[:3, 2] * np.array([1.0, 0.0, 1.0])
        fwd = fwd / max(np.linalg.norm(fwd), 1e-9)
        lamp = Tc[:3, 3] + np.array([0.0, 0.9, 0.0]) + 1.2 * Tc[:3, 2]
        lv = [X[k] - float(lamp[k]) for k in range(3)]
        dist2 = torch.addcmul(torch.addcmul(lv[0] * lv[0], lv[1], lv[1]), lv[2], lv[2])
        inv = 1.0 / dist2.sqrt().clamp(min=1e-3)
        # Dot products with the unit direction lv / |lv| without forming it.
        lf = torch.add(lv[0] * float(fwd[0]), lv[2], alpha=float(fwd[2]))  # fwd has no y
        cone = torch.exp((lf * inv - 1.0) / 0.015)
        nlv = torch.addcmul(torch.addcmul(normal[0] * lv[0], normal[1], lv[1]), normal[2], lv[2])
        ndl = (nlv * -inv).clamp(min=0)
        return 60.0 * cone * ndl / (dist2 + 2.0)

    def _ground_albedo(self, X, t, dn, fx):
        f32 = dict(dtype=torch.float32, device=self.dev)
        x, z = X[:, 0], X[:, 2]
        s, lat = self._sample(self.g_s_lat, x, z)
        al = lat.abs()
        # Pixel footprint on the ground (m): grows with distance and at grazing angles.
        # (t / fx is the footprint across the ray; the ground is seen at 1 / |cos| more.)
        fp = ((t / fx) / dn[:, 1].abs().clamp(min=0.05)).clamp(min=1e-3)
        n1 = self._fbm(x, z, fp, (3.0, 0.7, 0.15))
        asphalt = (0.085 + 0.035 * n1)[:, None] * torch.tensor([1.0, 1.0, 1.04], **f32)
        # Tyre tracks (slightly darker and smoother) in every lane.
        lane_pos = (lat.abs() - 1.75) % 3.5
        track = _band(lane_pos, 0.85, 0.35, fp) + _band(lane_pos, 2.65, 0.35, fp)
        asphalt = asphalt * (1 - 0.12 * track)[:, None]
        if self.look.wet:
            asphalt = asphalt * 0.6
        # Markings.
        dash = _band((s % 9.0), 1.5, 1.5, fp)  # 3 m dashes every 9 m
        white = (_band(al, 0.15, 0.06, fp)  # double centre line
                 + _band(al, 3.5, 0.065, fp) * dash
                 + _band(al, CARRIAGEWAY - 0.1, 0.08, fp)).clamp(0, 1)
        # Intersections: the cross street, zebra crossings and stop lines.
        if len(self.crossings):
            dsc = s[:, None] - self.crossings[None, :]
            ds = dsc.gather(1, dsc.abs().argmin(1, keepdim=True)).squeeze(1)
            box = (ds.abs() < CARRIAGEWAY).float()
            zebra_zone = _band(ds.abs(), CARRIAGEWAY + 3.5, 1.5, fp) * (al < CARRIAGEWAY).float()
            stripes = _band(_mod_exact(lat, 1.0), 0.5, 0.25, fp)
            stop = _band(ds, -(CARRIAGEWAY + 6.0), 0.2, fp) * ((lat > 0.2) & (lat < CARRIAGEWAY)).float()
            white = (white * (1 - box) + zebra_zone * stripes + stop).clamp(0, 1)
            cross_street = box > 0
        else:
            cross_street = torch.zeros_like(al, dtype=torch.bool)
        marking = torch.tensor([0.62, 0.62, 0.60], **f32) * (0.85 + 0.15 * n1[:, None])
        col = asphalt * (1 - white[:, None]) + marking * white[:, None]
        # Kerb, sidewalk paving and verge: only where the ground is off the carriageway.
        off = _nonzero((al > PARKING - 0.3) & ~cross_street)
        if len(off):
            alo, fpo, n1o = al.index_select(0, off), fp.index_select(0, off), n1.index_select(0, off)
            kerb = torch.tensor([0.30, 0.29, 0.27], **f32) * (0.9 + 0.1 * n1o[:, None])
            pu, pv = s.index_select(0, off) % 0.6, lat.index_select(0, off) % 0.6
            joints = ((1 - _band(pu, 0.3, 0.28, fpo)) + (1 - _band(pv, 0.3, 0.28, fpo))).clamp(0, 1)
            n2 = self._fbm(x.index_select(0, off) + 100, z.index_select(0, off), fpo, (6.0, 0.5), 11.0)
            paving = torch.tensor([0.24, 0.22, 0.20], **f32) * (0.9 + 0.15 * n1o[:, None]) * (1 - 0.35 * joints[:, None])
            verge = torch.stack([0.07 + 0.03 * n2, 0.10 + 0.04 * n2, 0.04 + 0.015 * n2], 1)
            if self.look.wet:
                paving, kerb = paving * 0.7, kerb * 0.7
            w_kerb = _band(alo, PARKING + 0.15, 0.15, fpo)[:, None]
            w_side = ((alo > PARKING) & (alo <= SIDEWALK)).float()[:, None] * (1 - w_kerb)
            w_road = (alo <= PARKING).float()[:, None] * (1 - w_kerb)
            w_verge = (alo > SIDEWALK).float()[:, None] * (1 - w_kerb)
            mixed = col.index_select(0, off) * w_road + kerb * w_kerb + paving * w_side + verge * w_verge
            col.index_copy_(0, off, mixed)
        return col

    def _prim_albedo(self, c, pi, t, dn, fx):
        """Albedo and emission (each (n, 3)) and world normal (3 vectors (n,)) of primitive
        pixels ``pi``, which are sorted by material (:data:`_MAT_ORDER`) so that each material
        is one slice."""
        f32 = dict(dtype=torch.float32, device=self.dev)
        idx = c["idx"]
        pid = c["pid"].index_select(0, pi)
        # Local hit point: q = R_p^T (o - c_p) + t R_p^T d.
        # Map primitive ids to their row among the candidates with a lookup table.
        lut = torch.full((self.world.num_prims,), -1, dtype=torch.int64, device=self.dev)
        lut[torch.from_numpy(idx).to(self.dev)] = torch.arange(len(idx), device=self.dev)
        loc = lut.index_select(0, pid)
        # Per-candidate frame (A = R_p^T R_c, local origin, R_p) and per-primitive constants,
        # each gathered in one go as rows (C, n): every component is a contiguous vector, and
        # the (n, 3) views below (q, half, colour) have contiguous columns.
        Rp_all = torch.tensor(c["Tp"][idx, :3, :3].reshape(-1, 9), **f32)
        fr = _gather_cols(torch.cat([c["A"].reshape(-1, 9), c["ol"], Rp_all], 1).T.contiguous(), loc)
        const = _gather_cols(self.prim_const_rows, pid)
        half, color = const[0:3].T, const[3:6].T
        seed, kind, mat = const[6], const[7].long(), const[8].long()
        seg = _material_slices(self.mat_rank_t.index_select(0, mat))
        xn = self.dcT[0].index_select(0, pi)
        yn = self.dcT[1].index_select(0, pi)
        dl = torch.stack([torch.addcmul(torch.addcmul(fr[3 * j + 2], fr[3 * j], xn), fr[3 * j + 1], yn)
                          for j in range(3)])
        q = torch.addcmul(fr[9:12], t[None], dl).T  # local hit point (n, 3)
        # The dominant axis of |q| / half, component-wise (argmax over the stride-n rows of
        # q was several times slower); ties go to the lower axis, as with argmax.
        hc = const[0:3].clamp(min=1e-6)
        r0, r1, r2 = (q[:, k].abs() / hc[k] for k in range(3))
        ax1 = r1 > r0
        ax2 = r2 > torch.maximum(r0, r1)
        axis = torch.where(ax2, 2, ax1.to(torch.int64))
        box = kind == BOX
        # Local normals, one vector per component: the box face (the sign of q on the dominant
        # axis); cylinder side (radial) or cap; sphere radial.
        q0, q1, q2 = q.T
        sq = q.T.sign()
        z = torch.zeros_like(r0)
        nl = [torch.where(~(ax1 | ax2), sq[0], z), torch.where(ax1 & ~ax2, sq[1], z), torch.where(ax2, sq[2], z)]
        cap = (q1.abs() >= half[:, 1] - 1e-4)
        cyl = kind == CYLINDER
        if bool(cyl.any()):
            rr = torch.sqrt(q0 * q0 + q2 * q2).clamp(min=1e-6)
            side = cyl & ~cap
            nl = [torch.where(side, q0 / rr, torch.where(cyl, z, nl[0])),
                  torch.where(cyl & cap, sq[1], torch.where(cyl, z, nl[1])),
                  torch.where(side, q2 / rr, torch.where(cyl, z, nl[2]))]
        sph = kind == SPHERE
        if bool(sph.any()):
            rs = torch.sqrt(q0 * q0 + q1 * q1 + q2 * q2).clamp(min=1e-6)
            nl = [torch.where(sph, qk / rs, nk) for qk, nk in zip((q0, q1, q2), nl, strict=True)]
        nx_, ny_, nz_ = nl
        nrm = [torch.addcmul(torch.addcmul(fr[12 + 3 * j] * nx_, fr[13 + 3 * j], ny_), fr[14 + 3 * j], nz_)
               for j in range(3)]  # R_p nl
        ndv = torch.addcmul(torch.addcmul(nrm[0] * dn[:, 0], nrm[1], dn[:, 1]), nrm[2], dn[:, 2]).abs().clamp(min=0.1)
        fp = (t / fx / ndv).clamp(min=1e-3)

        alb = color.clone()
        emit = torch.zeros_like(color)
        night = self.look.night
        # Face coordinates of boxes: a (horizontal along the face), h (height above the bottom).
        side_x = axis == 0
        a = torch.where(side_x, q[:, 2] + half[:, 2], q[:, 0] + half[:, 0])
        h = half[:, 1] - q[:, 1]
        top = box & (axis == 1) & (q[:, 1] < 0)

        j = seg[M_FACADE]
        if j is not None:
            aj, hj, fj, cj, sj = a[j], h[j], fp[j], color[j], seed[j]
            spacing = 2.2 + _mod_exact(sj, 7.0) * 0.2
            floor_h = 3.0 + _mod_exact(sj, 3.0) * 0.25
            ground_h = 4.0
            cu = (aj % spacing) / spacing
            cv = ((hj - ground_h) % floor_h) / floor_h
            win_w = 0.25 + _mod_exact(sj, 5.0) * 0.03
            fpu, fpv = fj / spacing, fj / floor_h
            win = _band(cu, 0.5, win_w, fpu) * _band(cv, 0.55, 0.27, fpv) * (hj > ground_h).float()
            shop = _band((aj % 7.0) / 7.0, 0.5, 0.38, fj / 7.0) * _band(hj, 1.9, 1.3, fj)
            cell = torch.floor(aj / spacing) * 7.13 + torch.floor((hj - ground_h) / floor_h) * 3.71 + sj
            rnd = self._tex(cell, cell * 0.37 + 11.0)
            wall_n = self._fbm(aj, hj, fj, (3.0, 0.8, 0.2), sj)
            cornice = _band(cv, 0.02, 0.03, fpv) * (hj > ground_h).float()
            wall = cj * (0.9 + 0.2 * wall_n[:, None]) * (1 - 0.3 * cornice[:, None])
            glass = torch.tensor([0.035, 0.045, 0.06], **f32) + 0.04 * rnd[:, None]
            wsum = (win + shop).clamp(0, 1)[:, None]
            col = wall * (1 - wsum) + glass * wsum
            roof = torch.tensor([0.16, 0.16, 0.17], **f32) * (0.8 + 0.4 * wall_n[:, None])
            col = torch.where(top[j][:, None], roof, col)
            alb[j] = col
            if self.look.lights > 0:
                lit = ((rnd > (0.55 if night else 0.85)).float() * wsum.squeeze(1))[:, None]
                warm = torch.tensor([1.0, 0.7, 0.35], **f32) * (0.4 + 0.8 * rnd[:, None])
                emit[j] = lit * warm * (1.0 if night else 0.3) * (~top[j]).float()[:, None]
        for mm in (M_CAR, M_BUS):
            j = seg[mm]
            if j is None:
                continue
            qj, hj_, ax, fj, cj = q[j], half[j], axis[j], fp[j], color[j]
            hh = hj_[:, 1] - qj[:, 1]  # height above the body's bottom
            col = cj * (0.92 + 0.08 * self._fbm(qj[:, 0] + qj[:, 1], qj[:, 2], fj, (0.5,))[:, None])
            bumper = (hh < 0.18).float()[:, None]
            col = col * (1 - bumper) + 0.03 * bumper
            front = (ax == 2) & (qj[:, 2] > 0)
            rear = (ax == 2) & (qj[:, 2] < 0)
            ex = hj_[:, 0] - qj[:, 0].abs()  # distance from the side edge
            lamp = _band(ex, 0.3, 0.18, fj) * _band(hh, 2 * hj_[:, 1] - 0.15, 0.09, fj)
            plate = _band(qj[:, 0], 0.0, 0.26, fj) * _band(hh, 0.3, 0.06, fj)
            col = torch.where(front[:, None], col * (1 - lamp[:, None]) + 0.8 * lamp[:, None], col)
            red = torch.tensor([0.5, 0.02, 0.01], **f32)
            col = torch.where(rear[:, None], col * (1 - lamp[:, None]) + red * lamp[:, None], col)
            col = torch.where((front | rear)[:, None], col * (1 - plate[:, None]) + 0.7 * plate[:, None], col)
            if mm == M_BUS:
                band_w = _band(hh, 2.0, 0.55, fj) * (1 - _band(qj[:, 2] % 1.3, 0.0, 0.06, fj))
                col = col * (1 - band_w[:, None]) + 0.04 * band_w[:, None]
            else:
                door = _band(qj[:, 2], 0.05, 0.012, fj) * (ax == 0).float()
                col = col * (1 - 0.6 * door[:, None])
            alb[j] = col
            e = torch.zeros_like(col)
            e = torch.where(front[:, None], lamp[:, None] * torch.tensor([1.0, 0.95, 0.8], **f32) * (6.0 if night else 0.3), e)
            e = torch.where(rear[:, None], lamp[:, None] * torch.tensor([1.0, 0.05, 0.02], **f32) * (2.0 if night else 0.15), e)
            emit[j] = e
        j = seg[M_GLASS]
        if j is not None:
            qj, hj_, ax, fj, cj = q[j], half[j], axis[j], fp[j], color[j]
            glass = torch.tensor([0.03, 0.035, 0.045], **f32).expand(j.stop - j.start, 3)
            pillar = torch.zeros_like(qj[:, 0])
            side = ax == 0
            pillar = torch.where(side, (1 - _band(qj[:, 2], 0, hj_[:, 2] - 0.14, fj)) + _band(qj[:, 2], -0.1, 0.06, fj), pillar)
            fb = ax == 2
            pillar = torch.where(fb, 1 - _band(qj[:, 0], 0, hj_[:, 0] - 0.09, fj), pillar)
            pillar = torch.where(box[j] & (ax == 1), torch.ones_like(pillar), pillar).clamp(0, 1)
            alb[j] = glass * (1 - pillar[:, None]) + cj * pillar[:, None]
        j = seg[M_TYRE]
        if j is not None:
            qj, hj_ = q[j], half[j]
            rr = torch.sqrt(qj[:, 0] ** 2 + qj[:, 2] ** 2) / hj_[:, 0]
            capj = cap[j]
            rim = (_band(rr, 0.0, 0.55, fp[j]) * capj.float())[:, None]
            alb[j] = (0.025 * (1 - rim) + 0.3 * rim).expand(-1, 3).contiguous()
        j = seg["cloth_wood_metal"]
        if j is not None:
            qj = q[j]
            n = self._fbm(qj[:, 0] * 2 + qj[:, 2] * 2, qj[:, 1], fp[j], (0.4, 0.1), seed[j])
            strength = torch.where(mat[j] == M_TRUNK, 0.4, 0.12)
            alb[j] = color[j] * (1 + strength * n)[:, None]
        j = seg[M_SKIN]
        if j is not None:
            qj, hj_ = q[j], half[j]
            hair = (qj[:, 1] < -0.25 * hj_[:, 0]).float()[:, None]
            hair_col = torch.tensor([0.05, 0.03, 0.02], **f32) * (1 + _mod_exact(seed[j], 5.0)[:, None] * 0.6)
            alb[j] = color[j] * (1 - hair) + hair_col * hair
        j = seg[M_LAMP]
        if j is not None:
            under = (axis[j] == 1) & (q[:, 1][j] > 0)
            alb[j] = torch.where(under[:, None], torch.full_like(color[j], 0.8), torch.full_like(color[j], 0.25))
            if self.look.lights > 0:
                emit[j] = under.float()[:, None] * torch.tensor([1.0, 0.8, 0.5], **f32) * 8.0 * self.look.lights
        j = seg[M_FOLIAGE]
        if j is not None:
            qj, fj = q[j], fp[j]
            n = self._fbm(qj[:, 0] + 0.7 * qj[:, 2], qj[:, 1] - 0.3 * qj[:, 2], fj, (1.2, 0.45, 0.15), seed[j])
            n2 = self._fbm(qj[:, 2] - 0.5 * qj[:, 0], qj[:, 1] * 1.3, fj, (0.7, 0.25), seed[j] + 5)
            alb[j] = color[j] * (0.75 + 0.45 * n + 0.3 * n2)[:, None].clamp(min=0.2)
        return alb.clamp(min=0), emit, nrm


# Material order of the primitive pixels in shading: the materials shaded together are adjacent.
_MAT_ORDER = (M_FACADE, M_CAR, M_BUS, M_GLASS, M_TYRE, M_SHIRT, M_TROUSERS, M_POLE, M_TRUNK, M_SKIN,
              M_LAMP, M_FOLIAGE)


def _material_rank() -> np.ndarray:
    rank = np.full(max(_MAT_ORDER) + 1, len(_MAT_ORDER), dtype=np.int64)
    rank[list(_MAT_ORDER)] = np.arange(len(_MAT_ORDER))
    return rank


def _material_slices(rank: torch.Tensor) -> dict:
    """Slices (or None when empty) of each material in pixels sorted by material ``rank`` (n,)."""
    ends = torch.bincount(rank, minlength=len(_MAT_ORDER) + 1).cumsum(0).tolist()
    starts = [0] + ends[:-1]
    seg = {m: (slice(starts[r], ends[r]) if ends[r] > starts[r] else None) for r, m in enumerate(_MAT_ORDER)}
    lo, hi = starts[_MAT_ORDER.index(M_SHIRT)], ends[_MAT_ORDER.index(M_TRUNK)]
    seg["cloth_wood_metal"] = slice(lo, hi) if hi > lo else None
    return seg


_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7],
                   [0, 4], [1, 5], [2, 6], [3, 7]])


def _nonzero(mask: torch.Tensor) -> torch.Tensor:
    """Indices (n,) int64 of the True entries of a 1-D bool ``mask``; on the CPU through NumPy,
    about 10x faster than torch.nonzero there."""
    if mask.device.type == "cpu":
        return torch.from_numpy(np.flatnonzero(mask.numpy()))
    return torch.nonzero(mask).squeeze(1)


def _gather_rows(rows: list, idx: torch.Tensor) -> torch.Tensor:
    """The entries ``idx`` (n,) of 3 vectors, as an (n, 3) view with contiguous columns."""
    return torch.stack([r.index_select(0, idx) for r in rows]).T


def _gather_cols(rows: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``rows.index_select(1, idx)`` for (C, K) ``rows``, one row at a time (a 1-D gather per
    row beats the strided gather along dim 1 on the CPU)."""
    out = rows.new_empty((rows.shape[0], len(idx)))
    for r in range(rows.shape[0]):
        torch.index_select(rows[r], 0, idx, out=out[r])
    return out


def _mod_exact(x: torch.Tensor, m: float) -> torch.Tensor:
    """``torch.remainder(x, m)`` as x - floor(x / m) m, several times faster on the CPU. Equal
    bit for bit where it is used: m a power of two (exact scaling), or x integer-valued and
    small (the quotient is then never within rounding of an integer it is not)."""
    return x - torch.floor(x * (1.0 / m) if m in (1.0, 256.0) else x / m) * m


def _band(x: torch.Tensor, centre, half_width, fp) -> torch.Tensor:
    """Anti-aliased indicator of |x - centre| < half_width for a pixel footprint ``fp``."""
    return ((half_width - (x - centre).abs()) / fp + 0.5).clamp(0, 1)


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
