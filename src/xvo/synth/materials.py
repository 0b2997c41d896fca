"""The material table of the primitives: colour constants and procedural patterns per material.

Each material is one :class:`Material` record in :data:`MATERIALS` (keyed by the ``M_*`` id of
:mod:`.world`; shirt, trousers, pole and trunk share one record): its colour constants and the
pattern function that writes the albedo and emission of its pixels. Patterns are functions of
the local hit point only (no view-dependent terms), so the rendered world stays
photometrically consistent under the flow.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import torch

from .world import (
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
)

Colour = float | tuple[float, ...]  # grey level, RGB, or a (day, night) pair of gains


@dataclass
class Surface:
    """The primitive pixels being shaded (n of them, sorted by material so that each material is
    one slice), in their primitive's local frame."""

    q: torch.Tensor  # (n, 3) local hit point
    half: torch.Tensor  # (n, 3) half extents of the primitive
    color: torch.Tensor  # (n, 3) base colour of the primitive
    seed: torch.Tensor  # (n,) float32 per-primitive seed (mod 997)
    mat: torch.Tensor  # (n,) int64 material id
    axis: torch.Tensor  # (n,) int64 dominant axis of |q| / half
    box: torch.Tensor  # (n,) bool the primitive is a box
    cap: torch.Tensor  # (n,) bool on the cap of a cylinder (|q_y| at half height)
    fp: torch.Tensor  # (n,) pixel footprint on the surface, metres
    a: torch.Tensor  # (n,) box face coordinate along the face, metres
    h: torch.Tensor  # (n,) box face coordinate: height above the bottom, metres
    top: torch.Tensor  # (n,) bool the top face of a box


@dataclass(frozen=True)
class Context:
    """What the patterns need besides the surface: the lighting and the noise functions."""

    night: bool
    lights: float  # lit windows, lamps and vehicle lights: 0 day, 0.3 dusk, 1 night
    f32: dict  # dtype and device of new tensors
    tex: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # value noise in [0, 1], (n,)
    fbm: Callable[..., torch.Tensor]  # octave noise, roughly [-1, 1], (n,)

    def rgb(self, c: Colour) -> torch.Tensor:
        """An RGB constant of the table as a (3,) tensor."""
        return torch.tensor(list(c), **self.f32)


# A pattern writes ``alb[j]`` and ``emit[j]`` ((n, 3) each) for the slice ``j`` of one material.
Pattern = Callable[[Context, Surface, slice, Mapping[str, Colour], int | str, torch.Tensor, torch.Tensor], None]


@dataclass(frozen=True)
class Material:
    """One entry of the table: colour constants and the pattern that applies them."""

    name: str
    colours: Mapping[str, Colour]
    pattern: Pattern


def _facade(cx: Context, s: Surface, j: slice, c: Mapping[str, Colour], key: int | str,
            alb: torch.Tensor, emit: torch.Tensor) -> None:
    """Walls with rows of windows above a shop-front storey, and a flat roof."""
    aj, hj, fj, cj, sj = s.a[j], s.h[j], s.fp[j], s.color[j], s.seed[j]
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
    rnd = cx.tex(cell, cell * 0.37 + 11.0)
    wall_n = cx.fbm(aj, hj, fj, (3.0, 0.8, 0.2), sj)
    cornice = _band(cv, 0.02, 0.03, fpv) * (hj > ground_h).float()
    wall = cj * (0.9 + 0.2 * wall_n[:, None]) * (1 - 0.3 * cornice[:, None])
    glass = cx.rgb(c["glass"]) + c["glass_variation"] * rnd[:, None]
    wsum = (win + shop).clamp(0, 1)[:, None]
    col = wall * (1 - wsum) + glass * wsum
    roof = cx.rgb(c["roof"]) * (0.8 + 0.4 * wall_n[:, None])
    top = s.top[j]
    col = torch.where(top[:, None], roof, col)
    alb[j] = col
    if cx.lights > 0:
        lit = ((rnd > c["lit_above"][cx.night]).float() * wsum.squeeze(1))[:, None]
        warm = cx.rgb(c["window_light"]) * (0.4 + 0.8 * rnd[:, None])
        emit[j] = lit * warm * c["window_gain"][cx.night] * (~top).float()[:, None]


def _vehicle(cx: Context, s: Surface, j: slice, c: Mapping[str, Colour], key: int | str,
             alb: torch.Tensor, emit: torch.Tensor) -> None:
    """Car and bus bodies: paint, bumper, head and tail lamps, plates; a bus window band or a
    car door seam."""
    qj, hj_, ax, fj, cj = s.q[j], s.half[j], s.axis[j], s.fp[j], s.color[j]
    hh = hj_[:, 1] - qj[:, 1]  # height above the body's bottom
    col = cj * (0.92 + 0.08 * cx.fbm(qj[:, 0] + qj[:, 1], qj[:, 2], fj, (0.5,))[:, None])
    bumper = (hh < 0.18).float()[:, None]
    col = col * (1 - bumper) + c["bumper"] * bumper
    front = (ax == 2) & (qj[:, 2] > 0)
    rear = (ax == 2) & (qj[:, 2] < 0)
    ex = hj_[:, 0] - qj[:, 0].abs()  # distance from the side edge
    lamp = _band(ex, 0.3, 0.18, fj) * _band(hh, 2 * hj_[:, 1] - 0.15, 0.09, fj)
    plate = _band(qj[:, 0], 0.0, 0.26, fj) * _band(hh, 0.3, 0.06, fj)
    col = torch.where(front[:, None], col * (1 - lamp[:, None]) + c["head_lamp"] * lamp[:, None], col)
    red = cx.rgb(c["tail_lamp"])
    col = torch.where(rear[:, None], col * (1 - lamp[:, None]) + red * lamp[:, None], col)
    col = torch.where((front | rear)[:, None], col * (1 - plate[:, None]) + c["plate"] * plate[:, None], col)
    if key == M_BUS:
        band_w = _band(hh, 2.0, 0.55, fj) * (1 - _band(qj[:, 2] % 1.3, 0.0, 0.06, fj))
        col = col * (1 - band_w[:, None]) + c["window_band"] * band_w[:, None]
    else:
        door = _band(qj[:, 2], 0.05, 0.012, fj) * (ax == 0).float()
        col = col * (1 - 0.6 * door[:, None])
    alb[j] = col
    e = torch.zeros_like(col)
    e = torch.where(front[:, None], lamp[:, None] * cx.rgb(c["head_light"]) * c["head_gain"][cx.night], e)
    e = torch.where(rear[:, None], lamp[:, None] * cx.rgb(c["tail_light"]) * c["tail_gain"][cx.night], e)
    emit[j] = e


def _glass(cx: Context, s: Surface, j: slice, c: Mapping[str, Colour], key: int | str,
           alb: torch.Tensor, emit: torch.Tensor) -> None:
    """Vehicle cabins: dark glass framed by pillars and roof in the body colour."""
    qj, hj_, ax, fj, cj = s.q[j], s.half[j], s.axis[j], s.fp[j], s.color[j]
    glass = cx.rgb(c["glass"]).expand(j.stop - j.start, 3)
    pillar = torch.zeros_like(qj[:, 0])
    side = ax == 0
    pillar = torch.where(side, (1 - _band(qj[:, 2], 0, hj_[:, 2] - 0.14, fj)) + _band(qj[:, 2], -0.1, 0.06, fj), pillar)
    fb = ax == 2
    pillar = torch.where(fb, 1 - _band(qj[:, 0], 0, hj_[:, 0] - 0.09, fj), pillar)
    pillar = torch.where(s.box[j] & (ax == 1), torch.ones_like(pillar), pillar).clamp(0, 1)
    alb[j] = glass * (1 - pillar[:, None]) + cj * pillar[:, None]


def _tyre(cx: Context, s: Surface, j: slice, c: Mapping[str, Colour], key: int | str,
          alb: torch.Tensor, emit: torch.Tensor) -> None:
    """Black rubber with a grey rim on the caps."""
    qj, hj_ = s.q[j], s.half[j]
    rr = torch.sqrt(qj[:, 0] ** 2 + qj[:, 2] ** 2) / hj_[:, 0]
    rim = (_band(rr, 0.0, 0.55, s.fp[j]) * s.cap[j].float())[:, None]
    alb[j] = (c["rubber"] * (1 - rim) + c["rim"] * rim).expand(-1, 3).contiguous()


def _grain(cx: Context, s: Surface, j: slice, c: Mapping[str, Colour], key: int | str,
           alb: torch.Tensor, emit: torch.Tensor) -> None:
    """Cloth, wood and metal: the base colour with noise (strong bark on trunks)."""
    qj = s.q[j]
    n = cx.fbm(qj[:, 0] * 2 + qj[:, 2] * 2, qj[:, 1], s.fp[j], (0.4, 0.1), s.seed[j])
    strength = torch.where(s.mat[j] == M_TRUNK, c["trunk_grain"], c["grain"])
    alb[j] = s.color[j] * (1 + strength * n)[:, None]


def _skin(cx: Context, s: Surface, j: slice, c: Mapping[str, Colour], key: int | str,
          alb: torch.Tensor, emit: torch.Tensor) -> None:
    """Heads: skin with dark hair on top."""
    qj, hj_ = s.q[j], s.half[j]
    hair = (qj[:, 1] < -0.25 * hj_[:, 0]).float()[:, None]
    hair_col = cx.rgb(c["hair"]) * (1 + _mod_exact(s.seed[j], 5.0)[:, None] * 0.6)
    alb[j] = s.color[j] * (1 - hair) + hair_col * hair


def _lamp(cx: Context, s: Surface, j: slice, c: Mapping[str, Colour], key: int | str,
          alb: torch.Tensor, emit: torch.Tensor) -> None:
    """Street-lamp heads: a grey housing with a bright underside that glows when lit."""
    under = (s.axis[j] == 1) & (s.q[:, 1][j] > 0)
    cj = s.color[j]
    alb[j] = torch.where(under[:, None], torch.full_like(cj, c["diffuser"]), torch.full_like(cj, c["housing"]))
    if cx.lights > 0:
        emit[j] = under.float()[:, None] * cx.rgb(c["light"]) * c["light_gain"] * cx.lights


def _foliage(cx: Context, s: Surface, j: slice, c: Mapping[str, Colour], key: int | str,
             alb: torch.Tensor, emit: torch.Tensor) -> None:
    """Tree crowns: the base colour under two layers of leafy noise."""
    qj, fj, sj = s.q[j], s.fp[j], s.seed[j]
    n = cx.fbm(qj[:, 0] + 0.7 * qj[:, 2], qj[:, 1] - 0.3 * qj[:, 2], fj, (1.2, 0.45, 0.15), sj)
    n2 = cx.fbm(qj[:, 2] - 0.5 * qj[:, 0], qj[:, 1] * 1.3, fj, (0.7, 0.25), sj + 5)
    alb[j] = s.color[j] * (0.75 + 0.45 * n + 0.3 * n2)[:, None].clamp(min=0.2)


_VEHICLE: dict[str, Colour] = {
    "bumper": 0.03, "head_lamp": 0.8, "tail_lamp": (0.5, 0.02, 0.01), "plate": 0.7,
    "window_band": 0.04,  # bus only
    "head_light": (1.0, 0.95, 0.8), "head_gain": (0.3, 6.0),
    "tail_light": (1.0, 0.05, 0.02), "tail_gain": (0.15, 2.0),
}

# The table, in shading order. Gains given as (day, night) pairs are indexed by ``Context.night``.
MATERIALS: dict[int | str, Material] = {
    M_FACADE: Material("facade", {
        "glass": (0.035, 0.045, 0.06), "glass_variation": 0.04, "roof": (0.16, 0.16, 0.17),
        "window_light": (1.0, 0.7, 0.35), "window_gain": (0.3, 1.0), "lit_above": (0.85, 0.55),
    }, _facade),
    M_CAR: Material("car", _VEHICLE, _vehicle),
    M_BUS: Material("bus", _VEHICLE, _vehicle),
    M_GLASS: Material("glass", {"glass": (0.03, 0.035, 0.045)}, _glass),
    M_TYRE: Material("tyre", {"rubber": 0.025, "rim": 0.3}, _tyre),
    "cloth_wood_metal": Material("cloth_wood_metal", {"grain": 0.12, "trunk_grain": 0.4}, _grain),
    M_SKIN: Material("skin", {"hair": (0.05, 0.03, 0.02)}, _skin),
    M_LAMP: Material("lamp", {"diffuser": 0.8, "housing": 0.25, "light": (1.0, 0.8, 0.5),
                              "light_gain": 8.0}, _lamp),
    M_FOLIAGE: Material("foliage", {}, _foliage),
}


def shade_materials(cx: Context, s: Surface, seg: Mapping[int | str, slice | None],
                    alb: torch.Tensor, emit: torch.Tensor) -> None:
    """Write the albedo ``alb`` and emission ``emit`` ((n, 3) each, in place) of every material
    present in ``seg`` (:func:`_material_slices`) from the table."""
    for key, mat in MATERIALS.items():
        j = seg[key]
        if j is not None:
            mat.pattern(cx, s, j, mat.colours, key, alb, emit)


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


def _mod_exact(x: torch.Tensor, m: float) -> torch.Tensor:
    """``torch.remainder(x, m)`` as x - floor(x / m) m, several times faster on the CPU. Equal
    bit for bit where it is used: m a power of two (exact scaling), or x integer-valued and
    small (the quotient is then never within rounding of an integer it is not)."""
    return x - torch.floor(x * (1.0 / m) if m in (1.0, 256.0) else x / m) * m


def _band(x: torch.Tensor, centre, half_width, fp) -> torch.Tensor:
    """Anti-aliased indicator of |x - centre| < half_width for a pixel footprint ``fp``."""
    return ((half_width - (x - centre).abs()) / fp + 0.5).clamp(0, 1)
