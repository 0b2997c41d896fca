"""Audio: loudness with speed, idle, length, panning of passing vehicles."""

from __future__ import annotations

import numpy as np
import pytest

from xvo.synth.audio import RATE, Source, ego_sound, num_samples, rpm_for_speed, synthesize
from xvo.synth.presets import PRESETS


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(x, dtype=np.float64) ** 2)))


@pytest.mark.parametrize("preset", ["kitti", "nuscenes", "youtube"])
def test_loudness_grows_monotonically_with_speed(preset):
    top = PRESETS[preset].speed_range[1]
    speeds = np.linspace(0.0, top * 1.2, 25)
    rms = []
    for v in speeds:
        frames = 10
        x = synthesize(np.arange(frames) / 10.0, np.full(frames, v), np.random.default_rng(0), fps=10.0,
                       events=False)
        rms.append(_rms(x[RATE // 10:]))
    assert np.all(np.diff(rms) > 0), np.round(rms, 4)
    assert rms[-1] > 8 * rms[0]


def test_idle_when_standing_is_near_silent():
    idle = synthesize(np.arange(20) / 10.0, np.zeros(20), np.random.default_rng(1), fps=10.0, events=False)
    cruise = synthesize(np.arange(20) / 10.0, np.full(20, 12.0), np.random.default_rng(1), fps=10.0, events=False)
    assert _rms(idle) < 0.006  # about -45 dBFS
    assert _rms(cruise) > 5 * _rms(idle)
    # Idle is an engine tone at ~800 rpm: the firing frequency (26.7 Hz) dominates.
    spec = np.abs(np.fft.rfft(idle[:, 0]))
    freqs = np.fft.rfftfreq(len(idle), 1 / RATE)
    assert abs(freqs[np.argmax(spec)] - 800 / 60 * 2) < 1.0


def test_rpm_follows_speed_and_gears():
    rpm = rpm_for_speed(np.array([0.0, 2.0, 4.4, 4.6, 15.0, 30.0]))
    assert rpm[0] == 800 and rpm[1] > 800 and rpm[3] < rpm[2]  # shift up drops the rpm
    assert np.all(rpm <= 4000)


@pytest.mark.parametrize("frames,fps", [(7, 10.0), (13, 12.0), (1, 10.0), (241, 12.0)])
def test_length_is_frames_over_fps(frames, fps):
    x = synthesize(np.arange(frames) / fps, np.full(frames, 5.0), np.random.default_rng(0), fps=fps)
    assert abs(len(x) - frames / fps * RATE) <= 1
    assert x.shape[1] == 2 and np.abs(x).max() <= 1.0
    assert num_samples(frames, fps) == len(x)


def test_passing_vehicle_is_panned_and_attenuated():
    n = 20
    times = np.arange(n) / 10.0
    right = Source(np.tile([6.0, 0.0, 2.0], (n, 1)), np.full(n, 10.0))
    far = Source(np.tile([-60.0, 0.0, 2.0], (n, 1)), np.full(n, 10.0))
    base = synthesize(times, np.zeros(n), np.random.default_rng(0), fps=10.0, events=False)
    near = synthesize(times, np.zeros(n), np.random.default_rng(0), fps=10.0, sources=[right], events=False)
    d = near - base
    assert _rms(d[:, 1]) > 2 * _rms(d[:, 0])  # louder on the right
    distant = synthesize(times, np.zeros(n), np.random.default_rng(0), fps=10.0, sources=[far], events=False)
    assert _rms(distant - base) < 0.3 * _rms(d)


def test_ego_sound_deterministic_per_seed():
    a = ego_sound(np.full(4410, 9.0), np.random.default_rng(3))
    b = ego_sound(np.full(4410, 9.0), np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)


def test_audibility_check_sees_a_source_passing_between_frames():
    # Regression guard for skipping never-audible sources: the frames are far away but the
    # straight path between them passes 1 m from the camera.
    from xvo.synth.audio import _min_distance

    assert _min_distance(np.array([[-100.0, 0.0, 1.0], [100.0, 0.0, 1.0]])) == pytest.approx(1.0)
    assert _min_distance(np.array([[3.0, 4.0, 0.0], [3.0, 4.0, 0.0]])) == pytest.approx(5.0)
    assert _min_distance(np.array([[0.0, 0.0, 90.0], [0.0, 0.0, 200.0]])) == pytest.approx(90.0)
