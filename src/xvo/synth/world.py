"""Scene content: the road world laid along a :class:`~xvo.synth.paths.Road`.

The world is a table of primitives (boxes, cylinders, spheres), each rigidly attached to a
*group*: group 0 is the static world, every moving vehicle or pedestrian is one group with a
pose per frame. Buildings, trees, street lamps and parked cars are static; traffic in both
directions and pedestrians on the sidewalks (and on zebra crossings) move. The ground is a
height field over (x, z) with the road coordinates (arclength, lateral offset) of every place,
from which the road markings are drawn.

Primitive frames: x right, y down, z forward (like the camera); a group's origin is on the
ground. Box half extents (hx, hy, hz); a cylinder's axis is its local y (radius, half height);
a sphere has radius hx.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .paths import CameraPath, Road

BOX, CYLINDER, SPHERE = 0, 1, 2
# Materials (see materials.MATERIALS).
(M_FACADE, M_CAR, M_GLASS, M_TYRE, M_SKIN, M_SHIRT, M_TROUSERS, M_POLE, M_LAMP, M_TRUNK,
 M_FOLIAGE, M_BUS) = range(1, 13)
CLASS_STATIC, CLASS_VEHICLE, CLASS_PEDESTRIAN = 0, 1, 2

CAR_PAINTS = np.array([
    [0.80, 0.80, 0.80], [0.03, 0.03, 0.035], [0.35, 0.36, 0.38], [0.55, 0.03, 0.02],
    [0.02, 0.08, 0.35], [0.60, 0.60, 0.62], [0.05, 0.20, 0.08], [0.70, 0.45, 0.05],
    [0.90, 0.88, 0.80], [0.15, 0.02, 0.02],
])
FACADES = np.array([
    [0.45, 0.16, 0.09], [0.55, 0.45, 0.32], [0.62, 0.60, 0.55], [0.30, 0.30, 0.32],
    [0.70, 0.62, 0.45], [0.40, 0.24, 0.15], [0.75, 0.74, 0.70], [0.25, 0.28, 0.35],
])
CLOTHES = np.array([
    [0.02, 0.02, 0.03], [0.40, 0.02, 0.02], [0.05, 0.10, 0.35], [0.55, 0.55, 0.52],
    [0.10, 0.25, 0.08], [0.60, 0.45, 0.20], [0.25, 0.15, 0.30], [0.80, 0.75, 0.30],
])
SKINS = np.array([[0.62, 0.40, 0.30], [0.40, 0.24, 0.15], [0.20, 0.11, 0.07], [0.70, 0.50, 0.38]])


@dataclass
class Ground:
    """Height field and road coordinates on a regular (x, z) grid in G (cell ``cell`` metres)."""

    x0: float
    z0: float
    cell: float
    elev: np.ndarray  # (nz, nx) ground y (down) in G
    s: np.ndarray  # (nz, nx) arclength of the nearest centreline point
    lat: np.ndarray  # (nz, nx) signed lateral offset
    flat: float | None  # the constant elevation when the ground is a plane


@dataclass
class World:
    """Primitives (K of them) attached to groups (G of them) with poses per frame."""

    prim_type: np.ndarray  # (K,) BOX / CYLINDER / SPHERE
    prim_group: np.ndarray  # (K,)
    prim_T: np.ndarray  # (K, 4, 4) primitive-to-group
    prim_half: np.ndarray  # (K, 3)
    prim_mat: np.ndarray  # (K,)
    prim_color: np.ndarray  # (K, 3) linear RGB albedo
    prim_seed: np.ndarray  # (K,) texture seed
    group_class: np.ndarray  # (G,) CLASS_*
    group_moving: np.ndarray  # (G,) bool
    group_poses: np.ndarray  # (G, N, 4, 4) group-to-G per frame (group 0: identity)
    group_speed: np.ndarray  # (G, N) m/s
    lamps: np.ndarray  # (L, 3) street-lamp light positions in G
    ground: Ground
    crossings: np.ndarray  # arclengths of intersections

    @property
    def num_prims(self) -> int:
        return len(self.prim_type)

    def prim_radius(self) -> np.ndarray:
        """Bounding-sphere radius (K,) of every primitive."""
        h = self.prim_half
        r = np.linalg.norm(h, axis=1)
        cyl = self.prim_type == CYLINDER
        r[cyl] = np.hypot(h[cyl, 0], h[cyl, 1])
        r[self.prim_type == SPHERE] = h[self.prim_type == SPHERE, 0]
        return r


class _Builder:
    def __init__(self, n_frames: int):
        self.n = n_frames
        self.prims: list[tuple] = []
        self.groups_class = [CLASS_STATIC]
        self.groups_moving = [False]
        self.groups_pose = [None]
        self.groups_speed = [None]
        self.lamps: list[np.ndarray] = []

    def group(self, cls: int, poses: np.ndarray, speed: np.ndarray) -> int:
        self.groups_class.append(cls)
        self.groups_moving.append(True)
        self.groups_pose.append(poses)
        self.groups_speed.append(speed)
        return len(self.groups_class) - 1

    def add(self, group: int, kind: int, T: np.ndarray, half, mat: int, color, seed: int) -> None:
        self.prims.append((kind, group, T, np.asarray(half, float), mat, np.asarray(color, float), seed))


def _T(R: np.ndarray | None = None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


_WHEEL_R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # cylinder axis y -> x


def vehicle_parts(rng: np.random.Generator) -> list[tuple]:
    """Primitives of one vehicle (car, van or bus) in its frame: (kind, T, half, mat, color)."""
    kind = rng.choice(3, p=[0.8, 0.14, 0.06])
    paint = CAR_PAINTS[rng.integers(len(CAR_PAINTS))] * rng.uniform(0.85, 1.1)
    parts = []
    if kind == 2:  # bus
        L, W, H = rng.uniform(10, 12), 2.5, 3.0
        parts.append((BOX, _T(t=(0, -0.35 - H / 2, 0)), (W / 2, H / 2, L / 2), M_BUS, paint))
        wheel_z, r = (0.35 * L, -0.3 * L), 0.5
    else:
        L = rng.uniform(3.9, 4.9) if kind == 0 else rng.uniform(4.8, 5.6)
        W = rng.uniform(1.7, 1.9)
        hb = 0.65 if kind == 0 else 1.1
        parts.append((BOX, _T(t=(0, -0.3 - hb / 2, 0)), (W / 2, hb / 2, L / 2), M_CAR, paint))
        hc = rng.uniform(0.5, 0.62) if kind == 0 else 0.75
        lc = L * (rng.uniform(0.45, 0.58) if kind == 0 else 0.78)
        zc = -L * 0.06 if kind == 0 else -L * 0.1
        parts.append((BOX, _T(t=(0, -0.3 - hb - hc / 2, zc)), (W * 0.45, hc / 2, lc / 2), M_GLASS, paint))
        wheel_z, r = (0.33 * L, -0.31 * L), 0.32
    for x in (-1, 1):
        for z in wheel_z:
            parts.append((CYLINDER, _T(_WHEEL_R, (x * (W / 2 - 0.1), -r, z)), (r, 0.12, r), M_TYRE,
                          (0.02, 0.02, 0.02)))
    return parts


def pedestrian_parts(rng: np.random.Generator) -> list[tuple]:
    h = rng.uniform(1.55, 1.92)
    k = h / 1.75
    shirt, trousers = CLOTHES[rng.integers(len(CLOTHES))], CLOTHES[rng.integers(len(CLOTHES))]
    skin = SKINS[rng.integers(len(SKINS))]
    legs = 0.84 * k
    torso = 0.62 * k
    return [
        (BOX, _T(t=(0, -legs / 2, 0)), (0.17 * k, legs / 2, 0.12 * k), M_TROUSERS, trousers),
        (BOX, _T(t=(0, -legs - torso / 2, 0)), (0.23 * k, torso / 2, 0.14 * k), M_SHIRT, shirt),
        (SPHERE, _T(t=(0, -legs - torso - 0.13 * k, 0)), (0.12 * k,) * 3, M_SKIN, skin),
    ]


def _clear_of_road(road_tree, road: Road, pts: np.ndarray, min_dist: float) -> bool:
    d, _ = road_tree.query(pts[:, [0, 2]])
    return bool((d >= min_dist).all())


def _footprint(T: np.ndarray, hx: float, hz: float) -> np.ndarray:
    loc = np.array([[sx * hx, 0.0, sz * hz, 1.0] for sx in (-1, 0, 1) for sz in (-1, 0, 1)])
    return (loc @ T.T)[:, :3]


def build_ground(road: Road, margin: float = 70.0) -> Ground:
    """Height field and road coordinates around the road (1 m cells, coarser for huge extents)."""
    from scipy.spatial import cKDTree

    lo = road.points[:, [0, 2]].min(0) - margin
    hi = road.points[:, [0, 2]].max(0) + margin
    cell = 1.0
    while np.prod((hi - lo) / cell) > 4e6:
        cell *= 2
    nx, nz = (np.ceil((hi - lo) / cell).astype(int) + 1)
    xs = lo[0] + np.arange(nx) * cell
    zs = lo[1] + np.arange(nz) * cell
    X, Z = np.meshgrid(xs, zs)
    q = np.stack([X.ravel(), Z.ravel()], 1)
    _, k = cKDTree(road.points[:, [0, 2]]).query(q)
    d = np.stack([q[:, 0] - road.points[k, 0], q[:, 1] - road.points[k, 2]], 1)
    s = road.s[k] + d[:, 0] * road.forward[k, 0] + d[:, 1] * road.forward[k, 2]
    lat = d[:, 0] * road.right[k, 0] + d[:, 1] * road.right[k, 2]
    elev = road.points[k, 1]
    flat = float(elev.mean()) if np.ptp(road.points[:, 1]) < 1e-3 else None
    if flat is not None:
        elev = np.full_like(elev, flat)
    shp = (nz, nx)
    return Ground(float(lo[0]), float(lo[1]), cell, elev.reshape(shp).astype(np.float32),
                  s.reshape(shp).astype(np.float32), lat.reshape(shp).astype(np.float32), flat)


def _lane_collides(s_obj: np.ndarray, l_obj: np.ndarray, path: CameraPath, half_len: float,
                   half_wid: float) -> bool:
    return bool(((np.abs(s_obj - path.s_cam) < half_len + 3.0)
                 & (np.abs(l_obj - path.lat_cam) < half_wid + 1.2)).any())


def _crossing_count(s_lo: float, s_hi: float, st, rng: np.random.Generator) -> int:
    """Intersections to place uniformly on ``[s_lo + 40, s_hi]`` of a given trajectory's road.

    The original rule (``st.crossings_per_km`` None) floors one per 250 m of the world, so a
    world under 250 m, every slow training slice, has none: a model never sees slow driving at
    an intersection. A rate draws a Poisson count, the same density for any length; kept
    optional so that worlds already rendered come out the same."""
    rate = st.crossings_per_km
    if rate is None:
        return max(0, int((s_hi - s_lo) / 250))
    return int(rng.poisson(rate * max(s_hi - s_lo - 40.0, 0.0) / 1000.0))


@dataclass
class _Layout:
    """What the world's builders share: the path and road, the stretch of road to fill, the
    intersections, the random stream and the primitives built so far."""

    path: CameraPath
    st: Any
    rng: np.random.Generator
    b: _Builder
    tree: Any
    s_lo: float
    s_hi: float
    crossings: np.ndarray

    @property
    def road(self):
        return self.path.road

    @property
    def cs(self):
        """The road's cross-section (``xvo.synth.presets.CrossSection``)."""
        return self.st.cross_section

    def near_crossing(self, s: float, clearance: float) -> bool:
        return bool(len(self.crossings)) and bool((np.abs(self.crossings - s) < clearance).any())

    def seed(self) -> int:
        return int(self.rng.integers(1, 2**30))


def _buildings(c: _Layout, side: int) -> None:
    """Buildings on one side of the road."""
    s = c.s_lo - c.rng.uniform(0, 10)
    while s < c.s_hi:
        front = c.rng.uniform(8, 30)
        sc = s + front / 2
        gap = c.rng.uniform(0.0, 8.0) if c.rng.random() < 0.6 else c.rng.uniform(8, 25)
        if not c.near_crossing(sc, front / 2 + 12):
            depth = c.rng.uniform(8, 20)
            height = c.rng.uniform(*c.st.building_height)
            setback = c.rng.uniform(0.0, 3.0) if c.rng.random() < 0.7 else c.rng.uniform(3, 10)
            lat = side * (c.cs.sidewalk + setback + depth / 2)
            T = c.road.pose_at(np.array(sc), np.array(lat))
            T[:3, 3] += -height / 2 * T[:3, 1]
            # Keep the box vertical: rebuild the rotation from the horizontal forward.
            f = T[:3, 2] * np.array([1.0, 0.0, 1.0])
            f /= np.linalg.norm(f)
            T[:3, :3] = np.stack([np.cross([0.0, 1.0, 0.0], f), [0.0, 1.0, 0.0], f], 1)
            if _clear_of_road(c.tree, c.road, _footprint(T, depth / 2, front / 2), c.cs.sidewalk + 0.2):
                color = FACADES[c.rng.integers(len(FACADES))] * c.rng.uniform(0.8, 1.15)
                c.b.add(0, BOX, T, (depth / 2, height / 2, front / 2), M_FACADE, color, c.seed())
        s += front + gap


def _kerb_objects(c: _Layout, side: int) -> None:
    """Trees and street lamps at the kerb of one side, parked cars in its parking strip."""
    s = c.s_lo + c.rng.uniform(0, 10)
    while s < c.s_hi:
        s += c.rng.uniform(7, 22)
        if c.near_crossing(s, 12):
            continue
        lat = side * c.rng.uniform(9.6, 10.2)
        T = c.road.pose_at(np.array(s), np.array(lat))
        if not _clear_of_road(c.tree, c.road, T[None, :3, 3], c.cs.parking + 0.3):
            continue
        hh = c.rng.uniform(1.2, 2.0)
        r = c.rng.uniform(1.4, 2.6)
        c.b.add(0, CYLINDER, T @ _T(t=(0, -hh, 0)), (c.rng.uniform(0.12, 0.22), hh, 0), M_TRUNK,
              (0.16, 0.10, 0.06), c.seed())
        green = np.array([0.06, 0.16, 0.04]) * c.rng.uniform(0.7, 1.4, 3)
        c.b.add(0, SPHERE, T @ _T(t=(0, -2 * hh - 0.7 * r, 0)), (r, r, r), M_FOLIAGE, green, c.seed())
    s = c.s_lo + c.rng.uniform(0, 30)
    while s < c.s_hi:
        s += c.rng.uniform(25, 40)
        if c.near_crossing(s, 9):
            continue
        T = c.road.pose_at(np.array(s), np.array(side * 9.4))
        if not _clear_of_road(c.tree, c.road, T[None, :3, 3], c.cs.parking + 0.2):
            continue
        h = c.rng.uniform(6.0, 8.0)
        c.b.add(0, CYLINDER, T @ _T(t=(0, -h / 2, 0)), (0.09, h / 2, 0), M_POLE, (0.3, 0.3, 0.3), c.seed())
        arm = T @ _T(t=(-side * 0.9, -h + 0.05, 0))
        c.b.add(0, BOX, arm, (0.9, 0.05, 0.05), M_POLE, (0.3, 0.3, 0.3), c.seed())
        head = T @ _T(t=(-side * 1.6, -h + 0.12, 0))
        c.b.add(0, BOX, head, (0.35, 0.07, 0.18), M_LAMP, (0.9, 0.9, 0.8), c.seed())
        c.b.lamps.append(head[:3, 3] + [0.0, 0.2, 0.0])
    s = c.s_lo
    while s < c.s_hi:
        s += c.rng.uniform(5.5, 9.0) if c.rng.random() < 0.7 else c.rng.uniform(10, 40)
        if c.rng.random() * 5.0 > c.st.parked_per_100m / 1.5 or c.near_crossing(s, 14):
            continue
        parts = vehicle_parts(c.rng)
        half_len = parts[0][2][2]
        if half_len > 3.0:
            continue
        lat = side * (c.cs.parking - 1.05)
        T = c.road.pose_at(np.array(s), np.array(lat), heading=side, yaw=c.rng.normal(0, 0.02))
        if not _clear_of_road(c.tree, c.road, _footprint(T, 0.95, half_len), c.cs.carriageway - 0.2):
            continue
        for kind, Tl, half, mat, color in parts:
            c.b.add(0, kind, T @ Tl, half, mat, color, c.seed())


def _moving_traffic(c: _Layout) -> None:
    """Moving traffic. Each lane has one speed, so vehicles of a lane never collide."""
    n, t = len(c.path.times), c.path.times
    v_mean = max(float(np.mean(c.path.speed)), 3.0)
    span_lo, span_hi = c.s_lo - 100.0, c.s_hi + 200.0
    for lane_lat, heading in [(lat, 1) for lat in c.cs.lanes] + [(-lat, -1) for lat in c.cs.lanes]:
        v_lane = v_mean * c.rng.uniform(0.7, 1.4) if heading > 0 else c.rng.uniform(6.0, 14.0)
        count = c.rng.poisson(c.st.vehicles_per_100m / 4 * (span_hi - span_lo) / 100.0)
        starts = np.sort(c.rng.uniform(span_lo, span_hi, count))
        last = -1e9
        for s0 in starts:
            if s0 - last < 14.0:
                continue
            parts = vehicle_parts(c.rng)
            half_len = parts[0][2][2]
            s_obj = s0 + heading * v_lane * t
            if _lane_collides(s_obj, np.full(n, lane_lat), c.path, half_len, 1.0):
                continue
            near = np.abs(s_obj - c.path.s_cam).min() < 150.0
            if not near:
                continue
            last = s0
            poses = c.road.pose_at(s_obj, np.full(n, lane_lat), heading)
            g = c.b.group(CLASS_VEHICLE, poses, np.full(n, v_lane))
            for kind, Tl, half, mat, color in parts:
                c.b.add(g, kind, Tl, half, mat, color, c.seed())


def _car_ahead(c: _Layout) -> None:
    """A car ahead in the camera's lane, following its speed profile."""
    n, t = len(c.path.times), c.path.times
    if c.rng.random() < min(0.9, 0.3 + 0.15 * c.st.vehicles_per_100m) and n > 1:
        gap = c.rng.uniform(12.0, 35.0) + 3.0 * np.sin(2 * np.pi * t / c.rng.uniform(15, 40) + c.rng.uniform(0, 6.3))
        s_obj = c.path.s_cam + gap
        lane = np.full(n, float(c.path.lat_cam[0]))
        poses = c.road.pose_at(s_obj, lane, 1)
        speed = np.abs(np.gradient(s_obj, t))
        g = c.b.group(CLASS_VEHICLE, poses, speed)
        for kind, Tl, half, mat, color in vehicle_parts(c.rng):
            c.b.add(g, kind, Tl, half, mat, color, c.seed())


def _pedestrians(c: _Layout) -> None:
    """Pedestrians walking on the sidewalks and over zebra crossings."""
    n, t = len(c.path.times), c.path.times
    count = c.rng.poisson(c.st.pedestrians_per_100m * (c.s_hi - c.s_lo) / 100.0)
    for _ in range(count):
        side = c.rng.choice([-1, 1])
        heading = c.rng.choice([-1, 1])
        v = c.rng.uniform(0.9, 1.6)
        s_obj = c.rng.uniform(c.s_lo, c.s_hi) + heading * v * t
        lat = np.full(n, side * c.rng.uniform(10.3, 12.1))
        poses = c.road.pose_at(s_obj, lat, heading)
        if not _clear_of_road(c.tree, c.road, poses[:, :3, 3], c.cs.parking + 0.4):
            continue
        _add_walker(c.b, c.rng, poses, t, v, c.seed)
    for sc in c.crossings:
        for _ in range(c.rng.poisson(1.0 + 0.3 * c.st.pedestrians_per_100m)):
            sz = sc + c.rng.choice([-1, 1]) * (c.cs.carriageway + 3.5) + c.rng.uniform(-1, 1)
            direction = c.rng.choice([-1, 1])
            v = c.rng.uniform(1.0, 1.5)
            lat = -direction * 11.5 + direction * ((c.rng.uniform(0, 40) + v * t) % 23.0)
            s_obj = np.full(n, sz)
            if _lane_collides(s_obj, lat, c.path, 0.5, 0.5):
                continue
            poses = c.road.pose_at(s_obj, lat, 1, yaw=direction * math.pi / 2)
            _add_walker(c.b, c.rng, poses, t, v, c.seed)


def build_world(path: CameraPath, st, rng: np.random.Generator, crossings: np.ndarray | None = None
                ) -> World:
    """Populate the world along ``path.road`` with densities from settings ``st``."""
    from scipy.spatial import cKDTree

    road = path.road
    n = len(path.times)
    b = _Builder(n)
    tree = cKDTree(road.points[:, [0, 2]])
    s_lo = max(path.s_cam.min() - 60.0, 0.0)
    s_hi = min(path.s_cam.max() + 150.0, road.length)
    if crossings is None:
        crossings = road.crossings
        if len(crossings) == 0 and path.source != "procedural":
            crossings = np.sort(rng.uniform(s_lo + 40, s_hi, size=_crossing_count(s_lo, s_hi, st, rng)))
    crossings = np.asarray(crossings, dtype=np.float64)
    c = _Layout(path, st, rng, b, tree, s_lo, s_hi, crossings)
    for side in (-1, 1):
        _buildings(c, side)
    for side in (-1, 1):
        _kerb_objects(c, side)
    _moving_traffic(c)
    _car_ahead(c)
    _pedestrians(c)

    K = len(b.prims)
    G = len(b.groups_class)
    group_poses = np.tile(np.eye(4), (G, n, 1, 1))
    group_speed = np.zeros((G, n))
    for g in range(1, G):
        group_poses[g] = b.groups_pose[g]
        group_speed[g] = b.groups_speed[g]
    return World(
        prim_type=np.array([p[0] for p in b.prims], dtype=np.int64).reshape(K),
        prim_group=np.array([p[1] for p in b.prims], dtype=np.int64).reshape(K),
        prim_T=np.array([p[2] for p in b.prims]).reshape(K, 4, 4),
        prim_half=np.array([p[3] for p in b.prims]).reshape(K, 3),
        prim_mat=np.array([p[4] for p in b.prims], dtype=np.int64).reshape(K),
        prim_color=np.array([p[5] for p in b.prims]).reshape(K, 3),
        prim_seed=np.array([p[6] for p in b.prims], dtype=np.int64).reshape(K),
        group_class=np.array(b.groups_class, dtype=np.int64),
        group_moving=np.array(b.groups_moving, dtype=bool),
        group_poses=group_poses,
        group_speed=group_speed,
        lamps=np.array(b.lamps).reshape(-1, 3),
        ground=build_ground(road),
        crossings=crossings,
    )


def _add_walker(b: _Builder, rng: np.random.Generator, poses: np.ndarray, times: np.ndarray, v: float,
                seed) -> None:
    # A slight vertical bob at the step rate (part of the group's rigid motion, so flow stays exact).
    n = len(poses)
    bob = 0.025 * np.sin(2 * np.pi * 1.8 * times + rng.uniform(0, 6.3))
    poses = poses.copy()
    poses[:, :3, 3] += bob[:, None] * poses[:, :3, 1]
    g = b.group(CLASS_PEDESTRIAN, poses, np.full(n, v))
    for kind, Tl, half, mat, color in pedestrian_parts(rng):
        b.add(g, kind, Tl, half, mat, color, seed())
