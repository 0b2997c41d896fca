"""Builders for tiny datasets and videos in the real on-disk formats (shared by tests/data)."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest


def encode_video(path: Path, times: list[float] | None = None, n: int = 20, fps: int = 25,
                 size: tuple[int, int] = (64, 48), audio_channels: int = 0, audio_rate: int = 48000,
                 rotation: int | None = None, tone_hz: float = 440.0, onset: float | None = None) -> Path:
    """Write an H.264 video (frame i: grey level ~ 10*i, a white bar at the left edge).

    ``times`` gives explicit frame timestamps in seconds (variable frame rate, ms time base);
    otherwise ``n`` frames at ``fps``. ``audio_channels`` 1/2 adds an AAC sine track of the same
    duration (silent before ``onset`` seconds when given); ``rotation`` sets the display matrix
    (counter-clockwise degrees)."""
    import av

    w, h = size
    if times is None:
        times = [i / fps for i in range(n)]
    with av.open(str(path), "w") as c:
        vs = c.add_stream("libx264", rate=fps)
        vs.width, vs.height, vs.pix_fmt = w, h, "yuv420p"
        vs.codec_context.time_base = Fraction(1, 1000)
        vs.time_base = Fraction(1, 1000)
        vs.options = {"preset": "ultrafast", "bf": "0"}
        if rotation is not None:
            vs.set_display_rotation(rotation)
        astream = None
        if audio_channels:
            astream = c.add_stream("aac", rate=audio_rate, layout="mono" if audio_channels == 1 else "stereo")
        for i, t in enumerate(times):
            img = np.full((h, w, 3), (10 * i) % 200 + 20, np.uint8)
            img[:, :4] = 255
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts = int(round(t * 1000))
            f.time_base = Fraction(1, 1000)
            for p in vs.encode(f):
                c.mux(p)
        for p in vs.encode():
            c.mux(p)
        if astream is not None:
            dur = times[-1] + (times[-1] - times[-2] if len(times) > 1 else 1 / fps)
            total = int(round(dur * audio_rate))
            t = np.arange(total) / audio_rate
            sig = (0.5 * np.sin(2 * np.pi * tone_hz * t)).astype(np.float32)
            if onset is not None:
                sig[t < onset] = 0.0
            for s0 in range(0, total, 1024):
                chunk = sig[s0 : s0 + 1024]
                planes = np.stack([chunk] * audio_channels)
                af = av.AudioFrame.from_ndarray(planes, format="fltp", layout="mono" if audio_channels == 1 else "stereo")
                af.sample_rate = audio_rate
                af.pts = s0
                af.time_base = Fraction(1, audio_rate)
                for p in astream.encode(af):
                    c.mux(p)
            for p in astream.encode():
                c.mux(p)
    return path


@pytest.fixture
def make_video():
    return encode_video


@pytest.fixture
def dashcam(shared_data: Path) -> Path:
    """The real dashcam clip of ../shared/data (skips when absent)."""
    p = shared_data / "real" / "dashcam" / "solidWhiteRight.mp4"
    if not p.is_file():
        pytest.skip(f"real data file not found: {p}")
    return p


def build_sequence(root: Path, seq: str = "00", n: int = 5, size: tuple[int, int] = (40, 64), fps: float = 10.0,
                   poses: bool = True, audio: bool = True, mask: bool = False, depth: bool = False,
                   flow: bool = False, seed: int = 0) -> np.ndarray:
    """A hand-made sequence in the common layout: textured frames, forward motion with a yaw
    turn, a 1 kHz audio ramp, and optional dense labels. Returns the absolute poses (n, 4, 4)."""
    from xvo import layout
    from xvo.geometry import euler_to_rotation, make_pose

    rng = np.random.default_rng(seed)
    H, W = size
    sp = layout.SequencePaths(Path(root), seq)
    for i in range(n):
        img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        layout.write_image(sp.image_dir / layout.frame_name(i), img)
        if mask:
            m = np.zeros((H, W), np.uint8)
            m[: H // 2, : W // 3] = 1
            m[H // 2 :, -W // 4 :] = 2
            layout.write_mask(sp.mask_dir / layout.frame_name(i), m)
        if depth:
            d = np.tile(np.linspace(2.0, 50.0, W), (H, 1)) + i
            d[0, 0] = 0
            layout.write_depth(sp.depth_dir / layout.frame_name(i), d)
        if flow and i < n - 1:
            yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
            f = np.stack([0.1 * xx - 2.0, 0.05 * yy + 1.0], -1)
            v = np.ones((H, W), bool)
            v[:, :2] = False
            layout.write_flow(sp.flow_dir / layout.frame_name(i), f, v)
    times = np.arange(n) / fps
    layout.write_times(sp.times, times)
    angles = np.stack([np.zeros(n), np.linspace(0, 20, n), np.linspace(0, 4, n)], 1)
    T = make_pose(euler_to_rotation(angles, degrees=True), np.stack([0.3 * np.arange(n), np.zeros(n), np.arange(n) * 1.5], 1))
    if poses:
        layout.write_poses(root, seq, T)
    if audio:
        t = np.arange(int(round((times[-1] + 1 / fps) * layout.AUDIO_RATE))) / layout.AUDIO_RATE
        left = 0.5 * np.sin(2 * np.pi * 1000 * t) * (t / t[-1])
        layout.write_audio(sp.audio, np.stack([left, 0.25 * np.ones_like(t)], 1))
    return T


@pytest.fixture
def make_sequence():
    return build_sequence
