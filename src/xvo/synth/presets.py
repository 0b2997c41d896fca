"""Domain presets after the paper's datasets, and the per-sequence draw of their random settings.

A :class:`Preset` fixes the camera (resolution, focal length, rate, mounting), the traffic and
the distributions of time of day and weather; :func:`draw_settings` turns a preset, a resolution
scale and a random generator into the concrete :class:`SceneSettings` of one sequence.

>>> p = get_preset("kitti")
>>> s = draw_settings(p, 0.25, np.random.default_rng(0))
>>> (s.width, s.height), round(float(s.K[0, 0]), 1)
((310, 94), 179.6)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class Preset:
    """A camera domain. Angles in degrees, lengths in metres, speeds in m/s."""

    name: str
    width: int
    height: int
    focal: float | None  # None: drawn from hfov_range
    cx: float | None = None  # principal point at full resolution (None: image centre)
    cy: float | None = None
    fps: float = 10.0
    hfov_range: tuple[float, float] | None = None
    camera_height: tuple[float, float] = (1.65, 1.65)
    pitch_deg: tuple[float, float] = (0.0, 0.0)  # positive looks down
    roll_deg: tuple[float, float] = (0.0, 0.0)
    yaw_deg: tuple[float, float] = (0.0, 0.0)  # mounting yaw relative to the driving direction
    speed_range: tuple[float, float] = (6.0, 14.0)  # cruise speeds of procedural paths
    vehicles_per_100m: float = 1.5  # moving traffic (both directions)
    parked_per_100m: float = 3.0
    pedestrians_per_100m: float = 1.0
    building_height: tuple[float, float] = (6.0, 18.0)
    times_of_day: dict[str, float] = field(default_factory=lambda: {"day": 1.0})
    weathers: dict[str, float] = field(default_factory=lambda: {"clear": 1.0})


PRESETS: dict[str, Preset] = {
    "kitti": Preset(
        "kitti", 1241, 376, 718.856, 607.1928, 185.2157, fps=10.0,
        camera_height=(1.65, 1.65), speed_range=(6.0, 13.0), vehicles_per_100m=1.0,
        parked_per_100m=4.0, pedestrians_per_100m=0.6, building_height=(6.0, 15.0),
        times_of_day={"day": 1.0}, weathers={"clear": 0.8, "overcast": 0.2},
    ),
    "nuscenes": Preset(
        "nuscenes", 1600, 900, 1266.4, 816.27, 491.51, fps=12.0,
        camera_height=(1.51, 1.51), pitch_deg=(0.5, 0.5), speed_range=(3.0, 11.0),
        vehicles_per_100m=4.0, parked_per_100m=5.0, pedestrians_per_100m=3.0,
        building_height=(8.0, 40.0), times_of_day={"day": 0.65, "dusk": 0.1, "night": 0.25},
        weathers={"clear": 0.6, "overcast": 0.2, "rain": 0.2},
    ),
    "argoverse2": Preset(
        "argoverse2", 2048, 1550, 1700.0, 1024.0, 775.0, fps=10.0,
        camera_height=(1.55, 1.55), pitch_deg=(1.0, 1.0), speed_range=(4.0, 14.0),
        vehicles_per_100m=2.5, parked_per_100m=4.0, pedestrians_per_100m=1.5,
        building_height=(6.0, 30.0), times_of_day={"day": 0.85, "dusk": 0.15},
        weathers={"clear": 0.7, "overcast": 0.3},
    ),
    "youtube": Preset(
        "youtube", 1280, 720, None, fps=10.0, hfov_range=(50.0, 110.0),
        camera_height=(1.1, 2.2), pitch_deg=(-4.0, 8.0), roll_deg=(-2.5, 2.5), yaw_deg=(-4.0, 4.0),
        speed_range=(3.0, 20.0), vehicles_per_100m=2.5, parked_per_100m=3.0,
        pedestrians_per_100m=1.5, building_height=(4.0, 35.0),
        times_of_day={"day": 0.6, "dusk": 0.2, "night": 0.2},
        weathers={"clear": 0.5, "overcast": 0.2, "rain": 0.15, "fog": 0.15},
    ),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise InputError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})") from None


@dataclass(frozen=True)
class CrossSection:
    """Cross-section of a road, in metres from the centreline (the same on both sides)."""

    lane_width: float
    lanes: tuple[float, ...]
    """Lane centres of one direction, inner to outer; the camera drives in the outer one."""
    carriageway: float
    """Half width of the driving lanes."""
    parking: float
    """Parking strip from ``carriageway`` to ``parking`` (the kerb line)."""
    sidewalk: float
    """Sidewalk from ``parking`` to ``sidewalk``; buildings beyond it."""


AVENUE = CrossSection(3.5, (1.75, 5.25), 7.0, 9.0, 12.5)
"""Two lanes each way: the structures on the far side are 12-18 m from the camera."""
STREET = CrossSection(3.25, (1.625,), 3.25, 5.25, 8.0)
"""One lane each way with parking on both sides, as in residential streets: parked cars 4-7 m
and buildings from about 10 m on the far side, so that the flow beside the road is as large
on the left as on the right (real residential video; on an avenue it is half)."""
CROSS_SECTIONS = {"avenue": AVENUE, "street": STREET}


@dataclass
class SceneSettings:
    """Concrete settings of one sequence (everything random already drawn)."""

    preset: str
    width: int
    height: int
    K: np.ndarray  # (3, 3) at the output resolution
    fps: float
    camera_height: float
    pitch_deg: float
    roll_deg: float
    yaw_deg: float
    speed_range: tuple[float, float]
    vehicles_per_100m: float
    parked_per_100m: float
    pedestrians_per_100m: float
    building_height: tuple[float, float]
    time_of_day: str
    weather: str
    crossings_per_km: float | None = None
    """Intersections along a given trajectory: a Poisson draw at this rate per km of the world's
    road (None: the original rule, one per whole 250 m, which gives a world under 250 m none)."""
    texture: float = 0.0
    """Contrast of the fine surface detail laid over every material (0: the original flat-coloured
    world; 1: asphalt grain, stains and wall detail about as contrasted as on real frames, where a
    patch-matching flow such as DIS reads nearly all of the motion)."""
    street: str = "avenue"
    """The road's cross-section, a key of :data:`CROSS_SECTIONS`."""

    @property
    def cross_section(self) -> CrossSection:
        return CROSS_SECTIONS[self.street]

    def to_json(self) -> dict:
        d = asdict(self)
        d["K"] = np.asarray(self.K).tolist()
        return d


def _choice(rng: np.random.Generator, table: dict[str, float]) -> str:
    keys = list(table)
    p = np.array([table[k] for k in keys], dtype=np.float64)
    return keys[int(rng.choice(len(keys), p=p / p.sum()))]


def draw_settings(
    preset: Preset, scale: float, rng: np.random.Generator, *, time_of_day: str | None = None,
    weather: str | None = None, focal_scale: float = 1.0, traffic_scale: float = 1.0,
    crossings_per_km: float | None = None, texture: float = 0.0, street: str = "avenue",
) -> SceneSettings:
    """Draw one sequence's settings; ``scale`` resizes the image and the intrinsics.

    ``focal_scale`` multiplies the focal length at the same image size (> 1: a narrower field
    of view, < 1: a wider one): the same drive seen through another lens, the domain shift a
    calibration-free model has to absorb. ``traffic_scale`` multiplies the preset's moving traffic
    (vehicles and pedestrians per 100 m): busier streets, whose moving objects a model must learn
    to tell apart from its own motion. ``crossings_per_km``: see
    :attr:`SceneSettings.crossings_per_km` (only with a rate do slow drives see intersections
    as often per metre as fast ones). ``texture``: see :attr:`SceneSettings.texture`;
    ``street``: :attr:`SceneSettings.street`."""
    if not (0.01 <= scale <= 4.0):
        raise InputError(f"scale must be in [0.01, 4], got {scale}")
    if not (0.2 <= focal_scale <= 5.0):
        raise InputError(f"focal_scale must be in [0.2, 5], got {focal_scale}")
    if not (0.0 <= traffic_scale <= 10.0):
        raise InputError(f"traffic_scale must be in [0, 10], got {traffic_scale}")
    check_crossings_per_km(crossings_per_km)
    check_texture(texture)
    check_street(street)
    w = max(8, int(round(preset.width * scale)))
    h = max(8, int(round(preset.height * scale)))
    sx, sy = w / preset.width, h / preset.height
    if preset.focal is None:
        hfov = math.radians(rng.uniform(*preset.hfov_range))
        f = 0.5 * w / math.tan(0.5 * hfov)
        cx = (w - 1) / 2 + rng.uniform(-0.02, 0.02) * w
        cy = (h - 1) / 2 + rng.uniform(-0.02, 0.02) * h
    else:
        f = preset.focal * sx
        # Pixel centres: u_scaled = s * (u + 0.5) - 0.5.
        cx = (preset.cx if preset.cx is not None else (preset.width - 1) / 2 + 0.5) * sx - 0.5 + 0.5 * sx
        cy = (preset.cy if preset.cy is not None else (preset.height - 1) / 2 + 0.5) * sy - 0.5 + 0.5 * sy
    f *= focal_scale
    K = np.array([[f, 0.0, cx], [0.0, f * (sy / sx if preset.focal else 1.0), cy], [0.0, 0.0, 1.0]])
    u = lambda r: float(rng.uniform(*r))  # noqa: E731
    tod = time_of_day or _choice(rng, preset.times_of_day)
    wea = weather or _choice(rng, preset.weathers)
    for v, names, what in ((tod, ("day", "dusk", "night"), "time of day"),
                           (wea, ("clear", "overcast", "rain", "fog"), "weather")):
        if v not in names:
            raise InputError(f"unknown {what} {v!r} (choose from {', '.join(names)})")
    return SceneSettings(
        preset=preset.name, width=w, height=h, K=K, fps=preset.fps,
        camera_height=u(preset.camera_height), pitch_deg=u(preset.pitch_deg),
        roll_deg=u(preset.roll_deg), yaw_deg=u(preset.yaw_deg), speed_range=preset.speed_range,
        vehicles_per_100m=preset.vehicles_per_100m * traffic_scale, parked_per_100m=preset.parked_per_100m,
        pedestrians_per_100m=preset.pedestrians_per_100m * traffic_scale, building_height=preset.building_height,
        time_of_day=tod, weather=wea, crossings_per_km=crossings_per_km, texture=float(texture), street=street,
    )


MAX_CROSSINGS_PER_KM = 50.0
MAX_TEXTURE = 4.0


def check_crossings_per_km(rate: float | None, name: str = "crossings_per_km") -> None:
    """Refuse a rate outside [0, MAX_CROSSINGS_PER_KM]; ``name`` is what the message calls it."""
    if rate is not None and not (0.0 <= rate <= MAX_CROSSINGS_PER_KM):
        raise InputError(f"{name} must be in [0, {MAX_CROSSINGS_PER_KM:g}], got {rate}")


def check_street(street: str, name: str = "street") -> None:
    """Refuse a cross-section name that is not a key of :data:`CROSS_SECTIONS`."""
    if street not in CROSS_SECTIONS:
        raise InputError(f"{name} must be one of {', '.join(CROSS_SECTIONS)}, got {street!r}")


def check_texture(texture: float, name: str = "texture") -> None:
    """Refuse a surface-detail contrast outside [0, MAX_TEXTURE] (NaN included)."""
    if not (isinstance(texture, (int, float)) and 0.0 <= texture <= MAX_TEXTURE):
        raise InputError(f"{name} must be in [0, {MAX_TEXTURE:g}], got {texture}")
