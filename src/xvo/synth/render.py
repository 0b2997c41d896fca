"""Rendering of the road world: the appearance of every pixel cast by :mod:`.geometry`, with
exact ground truth.

Ground truth comes from the hit itself (:class:`~.geometry.CastResult`): depth is the camera z
of the hit point, forward flow reprojects it into the next camera, the mask holds the class of
moving objects. Colours are procedural functions of the hit point in world (static) or object
(moving) coordinates (:mod:`.materials` for the primitives) and are lit without view-dependent
terms (except haze and, at night, headlights), so warping one frame by the flow reproduces the
other.

The module keeps the names it had before the split (geometry and materials are re-exported).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .geometry import (  # noqa: F401  (re-exported: the public names of this module)
    _EDGES,
    FAR,
    GROUND_FAR,
    INF,
    NEAR,
    Caster,
    CastResult,
    _hit_box,
    _hit_cylinder,
    _hit_sphere,
    _nonzero,
)
from .materials import (  # noqa: F401  (re-exported)
    _MAT_ORDER,
    MATERIALS,
    Context,
    Material,
    Surface,
    _band,
    _material_rank,
    _material_slices,
    _mod_exact,
    shade_materials,
)
from .paths import CameraPath
from .presets import SceneSettings
from .world import BOX, CYLINDER, SPHERE, World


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


# The surface detail of SceneSettings.texture: wavelengths (m) and contrast at texture 1.
DETAIL_SCALES = (1.1, 0.4, 0.15, 0.06)
DETAIL_CONTRAST = 1.2


def _noise_texture(seed: int = 12345, n: int = 256) -> torch.Tensor:
    """A periodic random texture (1, 1, n + 1, n + 1): the last row and column repeat the first,
    so bilinear sampling with align_corners wraps seamlessly."""
    g = np.random.default_rng(seed)
    a = g.random((n, n)).astype(np.float32)
    a = np.pad(a, ((0, 1), (0, 1)), mode="wrap")
    return torch.from_numpy(a)[None, None]


class Renderer(Caster):
    """Renders frames of one sequence. ``device`` may be 'cpu' or 'cuda'."""

    def __init__(self, world: World, path: CameraPath, st: SceneSettings, look: Look,
                 device: str | torch.device = "cpu"):
        super().__init__(world, path, st, device)
        self.look = look
        self._octave_cache: dict = {}
        self.tex = _noise_texture().to(self.dev)
        w = world
        self.crossings = torch.tensor(np.asarray(w.crossings, dtype=np.float32), device=self.dev)
        self.lamps = w.lamps
        self.lamp_map = self._lamp_map() if (look.lights > 0 and len(w.lamps)) else None
        # The appearance-only ground maps as (1, C, nz, nx) images for grid_sample (several
        # times faster than the gathers of :meth:`_lookup`, which the geometry keeps).
        self.g_s_lat = torch.stack([self.g_s, self.g_lat])[None]
        self.lamp_img = None if self.lamp_map is None else self.lamp_map[None, None]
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

    # ------------------------------------------------------------------ frame

    def render(self, i: int, flow: bool = True) -> Frame:
        """Render frame ``i`` with depth, mask and (for all but the last frame) flow to ``i + 1``."""
        c = self.cast(i)
        t, pid = c.t, c.pid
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
        d, o = self.rays(i)  # the rays of cast(i)
        depth = fr.depth.reshape(-1)  # t on labelled pixels, 0 elsewhere (t > NEAR > 0)
        pid = fr.prim.reshape(-1)
        group = torch.where(pid >= 0, self.prim_group_t.index_select(0, pid.clamp(min=0)), torch.zeros_like(pid))
        fl, fv = self._flow(i, depth, d, o, group, fr.moving.reshape(-1), depth > 0)
        return fl.reshape(self.H, self.W, 2), fv.reshape(self.H, self.W)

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

    def _detail(self, u: torch.Tensor, v: torch.Tensor, fp: torch.Tensor, seed: float | torch.Tensor = 0.0
                ) -> torch.Tensor | None:
        """The albedo factor (n,) of the fine surface detail at surface coordinates (u, v) (metres),
        or None when the sequence has none (``SceneSettings.texture`` 0). Grain, stains and wear at
        6 cm to 1.1 m, faded out below ~3 pixel footprints ``fp`` like every other pattern, so
        that a patch-matching flow finds on the synthetic surfaces about what it finds on real ones."""
        if self.st.texture <= 0:
            return None
        n = self._fbm(u, v, fp, DETAIL_SCALES, seed + 71.3)
        return (1.0 + DETAIL_CONTRAST * self.st.texture * n).clamp_(min=0.2)

    def _shade(self, i: int, c: CastResult, is_prim: torch.Tensor, is_ground: torch.Tensor) -> torch.Tensor:
        """Linear RGB radiance (P, 3) of the cast ``c`` of frame ``i``; ``is_prim`` and ``is_ground``
        (P,) bool mark the pixels that hit a primitive or the ground (the rest is sky)."""
        L = self.look
        t, o = c.t, c.o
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
            key = self.prim_rank_t.index_select(0, c.pid.index_select(0, pi))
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
        cs = self.st.cross_section
        carriageway, parking, sidewalk = cs.carriageway, cs.parking, cs.sidewalk
        # Tyre tracks (slightly darker and smoother) in every lane.
        lane_pos = (lat.abs() - cs.lanes[0]) % cs.lane_width
        track = _band(lane_pos, 0.85, 0.35, fp) + _band(lane_pos, cs.lane_width - 0.85, 0.35, fp)
        asphalt = asphalt * (1 - 0.12 * track)[:, None]
        if self.look.wet:
            asphalt = asphalt * 0.6
        # Markings.
        dash = _band((s % 9.0), 1.5, 1.5, fp)  # 3 m dashes every 9 m
        if len(cs.lanes) > 1:  # a double centre line, dashes between the lanes of a direction
            white = _band(al, 0.15, 0.06, fp) + _band(al, cs.lane_width, 0.065, fp) * dash
        else:  # a dashed centre line
            white = _band(al, 0.0, 0.06, fp) * dash
        white = (white + _band(al, carriageway - 0.1, 0.08, fp)).clamp(0, 1)
        # Intersections: the cross street, zebra crossings and stop lines.
        if len(self.crossings):
            dsc = s[:, None] - self.crossings[None, :]
            ds = dsc.gather(1, dsc.abs().argmin(1, keepdim=True)).squeeze(1)
            box = (ds.abs() < carriageway).float()
            zebra_zone = _band(ds.abs(), carriageway + 3.5, 1.5, fp) * (al < carriageway).float()
            stripes = _band(_mod_exact(lat, 1.0), 0.5, 0.25, fp)
            stop = _band(ds, -(carriageway + 6.0), 0.2, fp) * ((lat > 0.2) & (lat < carriageway)).float()
            white = (white * (1 - box) + zebra_zone * stripes + stop).clamp(0, 1)
            cross_street = box > 0
        else:
            cross_street = torch.zeros_like(al, dtype=torch.bool)
        marking = torch.tensor([0.62, 0.62, 0.60], **f32) * (0.85 + 0.15 * n1[:, None])
        col = asphalt * (1 - white[:, None]) + marking * white[:, None]
        # Kerb, sidewalk paving and verge: only where the ground is off the carriageway.
        off = _nonzero((al > parking - 0.3) & ~cross_street)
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
            w_kerb = _band(alo, parking + 0.15, 0.15, fpo)[:, None]
            w_side = ((alo > parking) & (alo <= sidewalk)).float()[:, None] * (1 - w_kerb)
            w_road = (alo <= parking).float()[:, None] * (1 - w_kerb)
            w_verge = (alo > sidewalk).float()[:, None] * (1 - w_kerb)
            mixed = col.index_select(0, off) * w_road + kerb * w_kerb + paving * w_side + verge * w_verge
            col.index_copy_(0, off, mixed)
        detail = self._detail(x, z, fp)
        return col if detail is None else col * detail[:, None]

    def _prim_albedo(self, c: CastResult, pi: torch.Tensor, t: torch.Tensor, dn: torch.Tensor,
                     fx: float) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        """Albedo and emission (each (n, 3)) and world normal (3 vectors (n,)) of primitive
        pixels ``pi``, which are sorted by material (:data:`_MAT_ORDER`) so that each material
        is one slice."""
        f32 = dict(dtype=torch.float32, device=self.dev)
        idx = c.idx
        pid = c.pid.index_select(0, pi)
        # Local hit point: q = R_p^T (o - c_p) + t R_p^T d.
        # Map primitive ids to their row among the candidates with a lookup table.
        lut = torch.full((self.world.num_prims,), -1, dtype=torch.int64, device=self.dev)
        lut[torch.from_numpy(idx).to(self.dev)] = torch.arange(len(idx), device=self.dev)
        loc = lut.index_select(0, pid)
        # Per-candidate frame (A = R_p^T R_c, local origin, R_p) and per-primitive constants,
        # each gathered in one go as rows (C, n): every component is a contiguous vector, and
        # the (n, 3) views below (q, half, colour) have contiguous columns.
        Rp_all = torch.tensor(c.Tp[idx, :3, :3].reshape(-1, 9), **f32)
        fr = _gather_cols(torch.cat([c.A.reshape(-1, 9), c.ol, Rp_all], 1).T.contiguous(), loc)
        const = _gather_cols(self.prim_const_rows, pid)
        half, color = const[0:3].T, const[3:6].T
        seed, kind, mat = const[6], const[7].long(), const[8].long()
        seg = _material_slices(self.mat_rank_t.index_select(0, mat))
        xn = self.dcT[0].index_select(0, pi)
        yn = self.dcT[1].index_select(0, pi)
        dl = torch.stack([torch.addcmul(torch.addcmul(fr[3 * j + 2], fr[3 * j], xn), fr[3 * j + 1], yn)
                          for j in range(3)])
        q = torch.addcmul(fr[9:12], t[None], dl).T  # local hit point (n, 3)
        axis, cap, nl = _local_normals(q, const[0:3], half, kind)
        box = kind == BOX
        q0, q1, q2 = q.T
        nx_, ny_, nz_ = nl
        nrm = [torch.addcmul(torch.addcmul(fr[12 + 3 * j] * nx_, fr[13 + 3 * j], ny_), fr[14 + 3 * j], nz_)
               for j in range(3)]  # R_p nl
        ndv = torch.addcmul(torch.addcmul(nrm[0] * dn[:, 0], nrm[1], dn[:, 1]), nrm[2], dn[:, 2]).abs().clamp(min=0.1)
        fp = (t / fx / ndv).clamp(min=1e-3)

        # Face coordinates of boxes: a (horizontal along the face), h (height above the bottom).
        side_x = axis == 0
        a = torch.where(side_x, q[:, 2] + half[:, 2], q[:, 0] + half[:, 0])
        h = half[:, 1] - q[:, 1]
        top = box & (axis == 1) & (q[:, 1] < 0)
        alb = color.clone()
        emit = torch.zeros_like(color)
        surf = Surface(q, half, color, seed, mat, axis, box, cap, fp, a, h, top)
        cx = Context(self.look.night, self.look.lights, f32, self._tex, self._fbm)
        shade_materials(cx, surf, seg, alb, emit)
        if self.st.texture > 0:
            # Detail in face coordinates (boxes), across the top (axis 1), or wrapped round a
            # cylinder or sphere: object-local, so it moves with a moving object.
            flat = box & (axis == 1)
            u = torch.where(flat, q0, torch.where(box, a, q0 + q2))
            v = torch.where(flat, q2, torch.where(box, h, q1))
            alb = alb * self._detail(u, v, fp, seed)[:, None]
        return alb.clamp(min=0), emit, nrm



def _gather_rows(rows: list, idx: torch.Tensor) -> torch.Tensor:
    """The entries ``idx`` (n,) of 3 vectors, as an (n, 3) view with contiguous columns."""
    return torch.stack([r.index_select(0, idx) for r in rows]).T


def _local_normals(q: torch.Tensor, half_rows: torch.Tensor, half: torch.Tensor, kind: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """The dominant axis of local hit points ``q`` (n, 3) scaled by the half sizes (``half_rows``
    (3, n), ``half`` (n, 3)), whether a hit is on a cylinder's cap, and the local normals (three
    (n,) vectors): the box face (the sign of q on the dominant axis), the cylinder side (radial) or
    cap, the sphere radial."""
    # The dominant axis of |q| / half, component-wise (argmax over the stride-n rows of
    # q was several times slower); ties go to the lower axis, as with argmax.
    hc = half_rows.clamp(min=1e-6)
    r0, r1, r2 = (q[:, k].abs() / hc[k] for k in range(3))
    ax1 = r1 > r0
    ax2 = r2 > torch.maximum(r0, r1)
    axis = torch.where(ax2, 2, ax1.to(torch.int64))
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
    return axis, cap, nl


def _gather_cols(rows: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``rows.index_select(1, idx)`` for (C, K) ``rows``, one row at a time (a 1-D gather per
    row beats the strided gather along dim 1 on the CPU)."""
    out = rows.new_empty((rows.shape[0], len(idx)))
    for r in range(rows.shape[0]):
        torch.index_select(rows[r], 0, idx, out=out[r])
    return out

