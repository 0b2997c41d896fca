"""Camera paths and the road they drive on.

Everything is expressed in the *render frame* G: gravity along +y (y down, like the KITTI
camera), the first camera at the origin. A :class:`Road` is the centreline polyline the world is
laid along; a :class:`CameraPath` holds the camera poses (in G and in the frame they are written
in), times, speed and the camera's place on the road.

Two sources:
- :func:`procedural_path`: straight roads, gentle curves and 90-degree turns at intersections,
  a wanted speed that changes every few seconds (traffic: slow-downs, speed-ups, halts) with
  bounded accelerations, stops at intersections, lane changes;
- :func:`path_from_poses`: any trajectory (e.g. a real KITTI / nuScenes / Argoverse 2 file):
  the road is built from the trajectory itself, the camera driving in the right lane, and the
  given poses are the ones written back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..geometry import euler_to_rotation
from .presets import SceneSettings

# Cross-sections of the road: xvo.synth.presets.CrossSection (AVENUE, STREET).

SAMPLE = 0.5  # centreline sampling step (m)
MARGIN = 160.0  # road built beyond the first and last camera positions (m)


@dataclass
class Road:
    """Centreline (M, 3) in G, sampled every ``SAMPLE`` m of arclength ``s`` (M,)."""

    points: np.ndarray
    s: np.ndarray
    forward: np.ndarray  # (M, 3) unit tangents
    right: np.ndarray  # (M, 3) unit, horizontal, forward x right = down-ish
    crossings: np.ndarray = field(default_factory=lambda: np.zeros(0))  # arclengths of intersections

    @classmethod
    def from_points(cls, pts: np.ndarray, crossings: np.ndarray | None = None) -> Road:
        step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        pts = pts[np.concatenate([[True], step > 1e-6])]
        d = np.diff(pts, axis=0)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(d, axis=1))])
        fwd = np.gradient(pts, s, axis=0)
        fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
        right = np.stack([fwd[:, 2], np.zeros(len(pts)), -fwd[:, 0]], 1)  # down x forward
        right /= np.linalg.norm(right, axis=1, keepdims=True)
        return cls(pts, s, fwd, right, np.zeros(0) if crossings is None else np.asarray(crossings))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def frame_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Point, forward, right (each (..., 3)) at arclengths ``s`` (...,), linearly interpolated."""
        s = np.asarray(s, dtype=np.float64)
        flat = s.reshape(-1)
        out = []
        for arr in (self.points, self.forward, self.right):
            out.append(np.stack([np.interp(flat, self.s, arr[:, k]) for k in range(3)], -1))
        p, f, r = out
        # Beyond the ends: extrapolate straight.
        for mask, k in ((flat < 0, 0), (flat > self.s[-1], -1)):
            if mask.any():
                p[mask] = self.points[k] + (flat[mask] - self.s[k])[:, None] * self.forward[k]
        f /= np.linalg.norm(f, axis=-1, keepdims=True)
        r /= np.linalg.norm(r, axis=-1, keepdims=True)
        shape = s.shape + (3,)
        return p.reshape(shape), f.reshape(shape), r.reshape(shape)

    def pose_at(self, s: np.ndarray, lateral: np.ndarray, heading: int | np.ndarray = 1,
                yaw: np.ndarray | float = 0.0) -> np.ndarray:
        """Object-to-G poses (..., 4, 4) at (s, lateral): origin on the ground, x right, y down,
        z forward along (heading=+1) or against (heading=-1) the road, turned by ``yaw``."""
        p, f, r = self.frame_at(s)
        lateral = np.asarray(lateral, dtype=np.float64)[..., None]
        h = np.asarray(heading, dtype=np.float64)[..., None] * np.ones_like(p[..., :1])
        yaw = np.asarray(yaw, dtype=np.float64)[..., None] * np.ones_like(p[..., :1])
        fwd = h * f
        rgt = h * r
        c, sn = np.cos(yaw), np.sin(yaw)
        fwd, rgt = c * fwd + sn * rgt, c * rgt - sn * fwd
        down = np.cross(fwd, rgt)
        T = np.zeros(p.shape[:-1] + (4, 4))
        T[..., :3, 0], T[..., :3, 1], T[..., :3, 2] = rgt, down, fwd
        T[..., :3, 3] = p + lateral * r
        T[..., 3, 3] = 1.0
        return T

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arclength and signed lateral offset (each (N,)) of points (N, 3) on the centreline."""
        from scipy.spatial import cKDTree

        tree = cKDTree(self.points[:, [0, 2]])
        _, k = tree.query(np.asarray(pts)[:, [0, 2]])
        d = pts - self.points[k]
        return self.s[k] + (d * self.forward[k]).sum(1), (d * self.right[k]).sum(1)


@dataclass
class CameraPath:
    """Camera poses and where they are on the road."""

    poses: np.ndarray  # (N, 4, 4) as written to the poses file
    poses_g: np.ndarray  # (N, 4, 4) camera-to-G
    times: np.ndarray  # (N,) seconds
    speed: np.ndarray  # (N,) m/s
    road: Road
    s_cam: np.ndarray  # (N,) arclength of the camera on the road
    lat_cam: np.ndarray  # (N,) lateral offset of the camera
    source: str = "procedural"


def _mount_rotation(st: SceneSettings) -> np.ndarray:
    # Positive pitch looks down: a rotation about x by -pitch.
    return euler_to_rotation(np.array([-st.pitch_deg, st.yaw_deg, st.roll_deg]), degrees=True)


def _camera_poses(road: Road, s: np.ndarray, lat: np.ndarray, st: SceneSettings) -> np.ndarray:
    # Heading change of a lane change: d(lateral)/d(arclength); zero while standing.
    if len(s) > 1:
        ds, dl = np.gradient(s), np.gradient(lat)
        dlat = np.where(ds > 1e-6, dl / np.where(ds > 1e-6, ds, 1.0), 0.0)
    else:
        dlat = np.zeros_like(s)
    T = road.pose_at(s, lat, 1, np.arctan(np.clip(dlat, -0.3, 0.3)))
    T[:, :3, 3] += -st.camera_height * T[:, :3, 1]  # up from the ground along the body's down axis
    T[:, :3, :3] = T[:, :3, :3] @ _mount_rotation(st)
    return T


def _speeds(poses: np.ndarray, times: np.ndarray) -> np.ndarray:
    if len(poses) < 2:
        return np.zeros(len(poses))
    p = poses[:, :3, 3]
    return np.abs(np.gradient(p, times, axis=0)).__pow__(2).sum(1) ** 0.5


def _speed_targets(duration: float, v_cruise: float, speed_range: tuple[float, float],
                   rng: np.random.Generator):
    """Piecewise-constant wanted speed over time: a new target every 2-6 s, drawn between a
    crawl and the top of the preset's range, with the occasional halt (target 0 for 1-4 s)."""
    edges, values, t = [0.0], [v_cruise], 0.0
    lo, hi = speed_range
    while t < duration:
        t += rng.uniform(2.0, 6.0)
        r = rng.random()
        if r < 0.12:
            v = 0.0
            edges.append(t)
            values.append(v)
            t += rng.uniform(1.0, 4.0)
            v = rng.uniform(lo, hi)
        elif r < 0.4:
            v = rng.uniform(0.15 * lo, lo)
        else:
            v = rng.uniform(lo, hi)
        edges.append(t)
        values.append(v)
    edges_a, values_a = np.asarray(edges), np.asarray(values)
    return lambda time: values_a[np.searchsorted(edges_a, time, side="right") - 1]


def _procedural_road(need: float, rng: np.random.Generator) -> tuple[Road, list, list]:
    """A road at least ``need`` m long: alternate straights, gentle curves and intersections (a
    90-degree turn or straight on). Returns it with its stop lines (s, wait) and turns (s0, s1, radius)."""
    curv, crossings, stops, turns = [], [], [], []
    s = 0.0
    curv.append(np.zeros(int(MARGIN / SAMPLE)))
    s += MARGIN
    while s < need:
        kind = rng.choice(3, p=[0.45, 0.3, 0.25])
        if kind == 0 or s < MARGIN + 30:
            n = int(rng.uniform(40, 160) / SAMPLE)
            curv.append(np.zeros(n))
        elif kind == 1:
            radius = rng.uniform(80, 400)
            angle = math.radians(rng.uniform(10, 45)) * rng.choice([-1, 1])
            n = max(2, int(abs(angle) * radius / SAMPLE))
            curv.append(np.full(n, angle / (n * SAMPLE)))
        else:
            crossings.append(s + 12.0)
            if rng.random() < 0.5:
                stops.append((s + 2.0, rng.uniform(2.0, 8.0)))  # stop line before the crossing
            if rng.random() < 0.6:
                radius = rng.uniform(12.0, 20.0)
                angle = math.pi / 2 * rng.choice([-1, 1])
                n = int(abs(angle) * radius / SAMPLE)
                curv.append(np.zeros(int(12.0 / SAMPLE)))
                turns.append((s + 12.0, s + 12.0 + n * SAMPLE, radius))
                curv.append(np.full(n, angle / (n * SAMPLE)))
                curv.append(np.zeros(int(14.0 / SAMPLE)))
            else:
                curv.append(np.zeros(int(30.0 / SAMPLE)))
        s = sum(len(c) for c in curv) * SAMPLE
    kappa = np.concatenate(curv)
    heading = np.concatenate([[0.0], np.cumsum(kappa[:-1] * SAMPLE)])
    pts = np.zeros((len(kappa), 3))
    pts[1:, 0] = np.cumsum(np.sin(heading[:-1]) * SAMPLE)
    pts[1:, 2] = np.cumsum(np.cos(heading[:-1]) * SAMPLE)
    return Road.from_points(pts, np.array(crossings)), stops, turns


def _speed_track(frames: int, st: SceneSettings, v_cruise: float, turns: list, stops: list,
                 rng: np.random.Generator) -> np.ndarray:
    """(frames,) arc length of the camera at each frame: bounded acceleration, curve speed limits
    and stops, simulated at ten steps a frame."""
    fps = st.fps
    duration = frames / fps
    sub = 10
    dt = 1.0 / (fps * sub)
    a_acc, a_dec, a_lat = rng.uniform(1.0, 2.0), 2.0, 2.5
    limits = [(t0, t1, math.sqrt(a_lat * r)) for t0, t1, r in turns]
    stop_list = list(stops)
    s_now = MARGIN
    v = 0.0 if rng.random() < 0.25 else v_cruise
    wait = rng.uniform(1.0, 3.0) if v == 0.0 else 0.0
    # Traffic: the wanted speed changes every few seconds (slow-downs, speed-ups, short stops),
    # so speed varies within a sequence as it does in real driving, not only between sequences.
    targets = _speed_targets(duration, v_cruise, st.speed_range, rng)
    s_track = np.empty(frames * sub + 1)
    for k in range(frames * sub + 1):
        s_track[k] = s_now
        if wait > 0:
            wait -= dt
            continue
        # Towards the wanted speed with bounded acceleration and braking (no jumps) ...
        target = float(targets(k * dt))
        v = max(v - a_dec * dt, target) if v > target else min(v + a_acc * dt, target)
        # ... under the braking curves of curve speed limits and stop lines ahead.
        v_allowed = v_cruise * 10.0
        for t0, t1, vl in limits:
            if s_now <= t1:
                d = max(t0 - s_now, 0.0)
                v_allowed = min(v_allowed, math.sqrt(vl * vl + 2 * a_dec * d))
        if stop_list:
            s_stop, w = stop_list[0]
            d = s_stop - s_now
            if d < 0.05:
                v, wait = 0.0, w
                stop_list.pop(0)
                continue
            v_allowed = min(v_allowed, math.sqrt(2 * a_dec * d))
        v = min(v, v_allowed)
        s_now += v * dt
    return s_track[::sub][:frames]


def _lane_offsets(frames: int, s_frames: np.ndarray, turns: list, rng: np.random.Generator,
                  lanes: tuple[float, ...]) -> np.ndarray:
    """(frames,) lateral offset: the outer right lane, with lane changes to the inner lane on
    straight stretches where there are two."""
    lat = np.full(frames, lanes[-1])
    if len(lanes) == 2 and frames > 20 and rng.random() < 0.6:
        s0, s1 = s_frames[0], s_frames[-1]
        starts = np.sort(rng.uniform(s0, s1, int(rng.integers(1, 4))))
        last_end = -np.inf
        for lo in starts:
            length = rng.uniform(30, 60)
            hi = lo + length
            if lo < last_end + 20 or any(t0 - 10 < hi and lo < t1 + 10 for t0, t1, _ in turns):
                continue
            cur = float(np.interp(lo, s_frames, lat))
            other = lanes[0] if cur > sum(lanes) / 2 else lanes[1]  # to the other lane and stay
            x = np.clip((s_frames - lo) / length, 0, 1)
            lat = lat + (other - cur) * (0.5 - 0.5 * np.cos(np.pi * x))
            last_end = hi
    return np.clip(lat, lanes[0], lanes[-1])


def procedural_path(frames: int, st: SceneSettings, rng: np.random.Generator) -> CameraPath:
    """A drive of ``frames`` frames: cruise, curves, intersection turns and stops, lane changes."""
    fps = st.fps
    duration = frames / fps
    v_cruise = rng.uniform(*st.speed_range)
    road, stops, turns = _procedural_road(v_cruise * 1.2 * duration + 2 * MARGIN + 50, rng)
    s_frames = _speed_track(frames, st, v_cruise, turns, stops, rng)
    lat = _lane_offsets(frames, s_frames, turns, rng, st.cross_section.lanes)
    T = _camera_poses(road, s_frames, lat, st)
    # Origin at the first camera position (rotation kept, so gravity stays +y).
    origin = T[0, :3, 3].copy()
    T[:, :3, 3] -= origin
    road = Road(road.points - origin, road.s, road.forward, road.right, road.crossings)
    times = np.arange(frames) / fps
    return CameraPath(T, T.copy(), times, _speeds(T, times), road, s_frames, lat, "procedural")


def gravity_frame(poses: np.ndarray) -> np.ndarray:
    """Rotation W (3, 3) from a trajectory's world into G: the mean camera y axis becomes +y
    (gravity), the first camera's forward direction, levelled, becomes +z."""
    down = poses[:, :3, 1].mean(0)
    down /= np.linalg.norm(down)
    f0 = poses[0, :3, 2] - (poses[0, :3, 2] @ down) * down
    if np.linalg.norm(f0) < 1e-6:
        raise InputError("the first camera looks straight up or down; cannot level the trajectory")
    f0 /= np.linalg.norm(f0)
    return np.stack([np.cross(down, f0), down, f0])


def path_from_poses(poses: np.ndarray, st: SceneSettings, source: str = "trajectory") -> CameraPath:
    """Build the road along given camera-to-world poses (N, 4, 4); they are kept exactly."""
    from scipy.ndimage import gaussian_filter1d

    poses = np.asarray(poses, dtype=np.float64)
    n = len(poses)
    W = gravity_frame(poses)
    Tg = np.tile(np.eye(4), (n, 1, 1))
    Tg[:, :3, :3] = W @ poses[:, :3, :3]
    Tg[:, :3, 3] = (poses[:, :3, 3] - poses[0, :3, 3]) @ W.T
    ground = Tg[:, :3, 3] + np.array([0.0, st.camera_height, 0.0])
    # Resample the ground track by horizontal arclength, smooth, extend straight at both ends.
    step = np.linalg.norm(np.diff(ground[:, [0, 2]], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])
    if s[-1] < 1.0:  # (almost) standing still: a straight road along the camera's heading
        f = Tg[0, :3, 2] * np.array([1, 0, 1])
        f = f / np.linalg.norm(f) if np.linalg.norm(f) > 1e-6 else np.array([0.0, 0.0, 1.0])
        track = ground[:1] + np.arange(0.0, 2.0, SAMPLE)[:, None] * f
    else:
        keep = np.concatenate([[True], step > 1e-6])
        s_u, g_u = s[keep], ground[keep]
        grid = np.arange(0.0, s_u[-1] + 1e-9, SAMPLE)
        track = np.stack([np.interp(grid, s_u, g_u[:, k]) for k in range(3)], 1)
        if len(track) > 8:
            track = gaussian_filter1d(track, sigma=4.0 / SAMPLE, axis=0, mode="nearest")
    if len(track) < 2:
        track = np.concatenate([track, track + [[0.0, 0.0, SAMPLE]]])
    ends = []
    for k in (0, -1):
        d = track[k] - track[k + 1] if k == 0 else track[k] - track[k - 1]
        d[1] = 0.0
        d = d / max(np.linalg.norm(d), 1e-9)
        ext = track[k] + np.arange(1, int(MARGIN / SAMPLE) + 1)[:, None] * SAMPLE * d
        ends.append(ext[::-1] if k == 0 else ext)
    track = np.concatenate([ends[0], track, ends[1]])
    lane = st.cross_section.lanes[-1]
    tmp = Road.from_points(track)
    centre = track - lane * tmp.right
    road = Road.from_points(centre)
    s_cam, lat_cam = road.project(ground)
    times = np.arange(n) / st.fps
    return CameraPath(poses.copy(), Tg, times, _speeds(Tg, times), road, s_cam, lat_cam, source)
