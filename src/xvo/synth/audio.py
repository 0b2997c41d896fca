"""The sound of the drive: stereo 44.1 kHz audio that follows the camera's motion.

- the ego engine: a harmonic tone at the firing frequency of a four-cylinder engine, whose
  rpm follows the speed through a five-gear box (idle when standing), louder under load;
- tyre and road noise (band-limited) and wind noise (low-passed) growing with speed;
- passing vehicles: engine and tyre sound, attenuated with distance and panned by bearing;
- rain on the roof in rain, and occasional ambient events (horns, birds, a distant siren).

The loudness grows monotonically with steady speed; a standing car only idles (near silent).
The length is ``round(frames / fps * 44100)`` samples, sample 0 at time 0 (docs/layout.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..layout import AUDIO_RATE

RATE = AUDIO_RATE  # audio.wav of the common layout
IDLE_RPM = 800.0
GEARS = (0.0, 4.5, 8.5, 13.0, 19.0)  # lower speed bound (m/s) of gears 1-5
SHIFT_RPM = (2600.0, 2700.0, 2800.0, 2900.0)  # rpm at the top of gears 1-4


@dataclass
class Source:
    """Another road user: position in the camera frame (N, 3) and speed (N,) per frame."""

    position: np.ndarray
    speed: np.ndarray
    kind: int = 1  # 1 vehicle, 2 pedestrian


def num_samples(frames: int, fps: float) -> int:
    return int(round(frames / fps * RATE))


def rpm_for_speed(v: np.ndarray) -> np.ndarray:
    """Engine rpm (same shape) for speeds ``v`` (m/s) with automatic gear changes."""
    v = np.asarray(v, dtype=np.float64)
    rpm = np.full_like(v, IDLE_RPM)
    lows = list(GEARS) + [60.0]
    for g in range(5):
        lo, hi = lows[g], lows[g + 1]
        top = SHIFT_RPM[g] if g < 4 else 4000.0
        base = IDLE_RPM if g == 0 else 1500.0
        sel = (v >= lo) & (v < hi)
        rpm[sel] = base + (v[sel] - lo) / (hi - lo) * (top - base)
    return np.maximum(rpm, IDLE_RPM)


def _filtered_noise(rng: np.random.Generator, n: int, band: tuple[float, float] | float,
                    kind: str) -> np.ndarray:
    from scipy.signal import butter, sosfilt

    x = rng.standard_normal(n)
    if kind == "band":
        sos = butter(2, band, btype="bandpass", fs=RATE, output="sos")
    else:
        sos = butter(2, band, btype="lowpass", fs=RATE, output="sos")
    y = sosfilt(sos, x)
    return y / max(float(np.sqrt(np.mean(y**2))), 1e-9)


def _one_pole(x: np.ndarray, tau: float) -> np.ndarray:
    from scipy.signal import lfilter

    a = np.exp(-1.0 / (tau * RATE))
    return lfilter([1 - a], [1, -a], x, zi=[x[0] * a])[0] if len(x) else x


def _engine(rng: np.random.Generator, rpm: np.ndarray, amp: np.ndarray, cylinders: int = 4,
            harmonics: int = 6) -> np.ndarray:
    f0 = rpm / 60.0 * cylinders / 2.0
    phase = 2 * np.pi * np.cumsum(f0) / RATE
    out = np.zeros_like(rpm)
    for k, a in enumerate((1.0, 0.6, 0.45, 0.3, 0.2, 0.12)[:harmonics], 1):
        out += a * np.sin(k * phase + rng.uniform(0, 2 * np.pi))
    # Firing roughness: a little amplitude modulation at the crank rate.
    out *= 1 + 0.15 * np.sin(phase / 2 + rng.uniform(0, 2 * np.pi))
    return out * amp / 1.05


def ego_sound(speed: np.ndarray, rng: np.random.Generator, accel: np.ndarray | None = None) -> np.ndarray:
    """Mono ego-vehicle sound for a per-sample speed (S,) m/s: engine, tyres, road, wind."""
    v = np.maximum(np.asarray(speed, dtype=np.float64), 0.0)
    n = len(v)
    if n == 0:
        return np.zeros(0)
    rpm = _one_pole(rpm_for_speed(v), 0.15)
    load = np.zeros(n) if accel is None else np.clip(accel / 2.0, 0, 1)
    vn = v / 20.0
    engine_amp = 0.004 + 0.010 * np.minimum(vn, 1.5) + 0.004 * (rpm - IDLE_RPM) / 3200.0 + 0.006 * load
    out = _engine(rng, rpm, engine_amp)
    out += 0.055 * vn**1.1 * _filtered_noise(rng, n, (300.0, 2000.0), "band")  # tyres
    out += 0.030 * vn * _filtered_noise(rng, n, 120.0, "low")  # road rumble
    out += 0.040 * vn**2 * _filtered_noise(rng, n, 500.0, "low")  # wind
    return out


def _min_distance(path: np.ndarray) -> float:
    """Smallest distance from the origin to the polyline through the points ``path`` (N, 3)."""
    p = np.asarray(path, dtype=np.float64)
    if len(p) < 2:
        return float(np.linalg.norm(p, axis=1).min()) if len(p) else np.inf
    a, d = p[:-1], np.diff(p, axis=0)
    dd = (d * d).sum(1)
    u = np.clip(-(a * d).sum(1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    return float(np.linalg.norm(a + u[:, None] * d, axis=1).min())


def _pan(position: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left/right gains and distance gain for positions (S, 3) in the camera frame."""
    dist = np.linalg.norm(position, axis=1)
    az = np.arctan2(position[:, 0], position[:, 2])  # positive: to the right
    p = np.clip(np.sin(az), -1, 1)
    left, right = np.cos((p + 1) * np.pi / 4), np.sin((p + 1) * np.pi / 4)
    return left, right, 4.0 / np.maximum(dist, 4.0)


def synthesize(times: np.ndarray, speed: np.ndarray, rng: np.random.Generator, *, fps: float,
               sources: list[Source] = (), rain: bool = False, events: bool = True) -> np.ndarray:
    """Stereo audio (S, 2) in [-1, 1] for a drive with per-frame ``speed`` (N,) at ``times`` (N,)."""
    n_frames = len(times)
    S = num_samples(n_frames, fps)
    ts = np.arange(S) / RATE
    frame_t = np.asarray(times, dtype=np.float64)
    v = np.interp(ts, frame_t, speed) if n_frames > 1 else np.full(S, float(speed[0]) if len(speed) else 0.0)
    acc = np.gradient(v) * RATE if S > 1 else np.zeros(S)
    mono = ego_sound(v, rng, _one_pole(acc, 0.3) if S > 1 else None)
    out = np.stack([mono, mono], 1)
    for src in sources:
        reach = 80.0 if src.kind == 1 else 20.0
        if _min_distance(src.position) > reach + 1e-3:
            continue  # never audible (the per-sample positions interpolate these linearly)
        pos = np.stack([np.interp(ts, frame_t, src.position[:, k]) for k in range(3)], 1)
        dist = np.linalg.norm(pos, axis=1)
        live = np.nonzero(dist < reach)[0]
        if not len(live):
            continue
        a, b = live[0], live[-1] + 1
        sv = np.interp(ts[a:b], frame_t, src.speed)
        if src.kind == 1:
            sig = _engine(rng, rpm_for_speed(sv), 0.012 + 0.01 * sv / 20.0, cylinders=int(rng.choice([4, 6])),
                          harmonics=4)
            sig += 0.05 * (sv / 20.0) ** 1.1 * _filtered_noise(rng, b - a, (300.0, 2500.0), "band")
        else:  # footsteps: short thumps at ~1.8 Hz
            step = (np.sin(2 * np.pi * 1.8 * ts[a:b] + rng.uniform(0, 6.3)) > 0.97).astype(float)
            sig = 0.01 * _one_pole(step, 0.004) * _filtered_noise(rng, b - a, 800.0, "low")
        gl, gr, gd = _pan(pos[a:b])
        out[a:b, 0] += sig * gl * gd
        out[a:b, 1] += sig * gr * gd
    if rain:
        r = 0.012 * _filtered_noise(rng, S, (1000.0, 8000.0), "band")
        out += np.stack([r, np.roll(r, 37)], 1)
    if events:
        t = rng.exponential(15.0)
        while t < S / RATE:
            _add_event(out, rng, int(t * RATE))
            t += rng.exponential(15.0)
    return np.tanh(out * 1.2) / 1.2


def _add_event(out: np.ndarray, rng: np.random.Generator, start: int) -> None:
    kind = rng.choice(["horn", "bird", "siren", "thump"], p=[0.3, 0.35, 0.15, 0.2])
    dur = {"horn": 0.5, "bird": 0.6, "siren": 3.0, "thump": 0.15}[kind]
    n = int(dur * RATE)
    t = np.arange(n) / RATE
    if kind == "horn":
        sig = np.sign(np.sin(2 * np.pi * 420 * t)) * 0.5 + np.sign(np.sin(2 * np.pi * 525 * t)) * 0.5
        amp = rng.uniform(0.01, 0.04)
    elif kind == "bird":
        f = 3500 + 1200 * np.sin(2 * np.pi * 9 * t)
        sig = np.sin(2 * np.pi * np.cumsum(f) / RATE) * (np.sin(2 * np.pi * 5 * t) > 0)
        amp = rng.uniform(0.005, 0.015)
    elif kind == "siren":
        f = 900 + 300 * np.sin(2 * np.pi * 0.8 * t)
        sig = np.sin(2 * np.pi * np.cumsum(f) / RATE)
        amp = rng.uniform(0.003, 0.01)
    else:
        sig = np.sin(2 * np.pi * 70 * t) * np.exp(-t * 30)
        amp = rng.uniform(0.01, 0.03)
    env = np.minimum(1.0, np.minimum(t, dur - t) / 0.02).clip(0, 1)
    sig = sig * env * amp
    p = rng.uniform(-1, 1)
    stop = min(len(out), start + n)
    m = stop - start
    if m <= 0:
        return
    out[start:stop, 0] += sig[:m] * np.cos((p + 1) * np.pi / 4)
    out[start:stop, 1] += sig[:m] * np.sin((p + 1) * np.pi / 4)
