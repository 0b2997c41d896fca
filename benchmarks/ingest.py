"""Ingest speed: video seconds per second on a 1080p clip (made here with PyAV).

Encodes a 1920 x 1080, 30 fps H.264 clip (a moving texture with sensor-like noise) and a stereo
48 kHz AAC track, then times ``ingest_video`` (10 fps, max side 640, JPEG, 44.1 kHz WAV) against
the peer most scripts use: an OpenCV ``VideoCapture`` loop that decodes every frame, keeps the one nearest to
each 0.1 s tick by ``CAP_PROP_POS_MSEC``, resizes with INTER_AREA and writes JPEGs (no audio).

    .venv/bin/python benchmarks/ingest.py [--seconds 10] [--repeat 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import numpy as np

from xvo.data.ingest import IngestOptions, ingest_video


def make_clip(path: Path, seconds: float, fps: int = 30, size=(1920, 1080)) -> None:
    import av
    import cv2

    w, h = size
    rng = np.random.default_rng(0)
    n = int(seconds * fps)
    tex = cv2.resize(rng.integers(0, 255, (h // 16 + 1, (w + 8 * n) // 16 + 2, 3), dtype=np.uint8),
                     None, fx=16, fy=16, interpolation=cv2.INTER_CUBIC)
    with av.open(str(path), "w") as c:
        vs = c.add_stream("libx264", rate=fps)
        vs.width, vs.height, vs.pix_fmt = w, h, "yuv420p"
        vs.bit_rate = 8_000_000  # a typical 1080p dashcam bit rate
        vs.options = {"preset": "veryfast"}
        a = c.add_stream("aac", rate=48000, layout="stereo")
        # sensor-like noise (a few cycled patterns) keeps the bit rate near a real dashcam's
        noise = [rng.integers(-10, 11, (h, w, 3), dtype=np.int16) for _ in range(5)]
        for i in range(n):
            x0 = (8 * i) % (tex.shape[1] - w)
            img = np.clip(tex[:h, x0 : x0 + w].astype(np.int16) + noise[i % 5], 0, 255).astype(np.uint8)
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts = i
            f.time_base = Fraction(1, fps)
            for p in vs.encode(f):
                c.mux(p)
        for p in vs.encode():
            c.mux(p)
        total = int(seconds * 48000)
        t = np.arange(total) / 48000
        sig = (0.3 * np.stack([np.sin(2 * np.pi * 220 * t), np.sin(2 * np.pi * 330 * t)])).astype(np.float32)
        for s0 in range(0, total, 1024):
            af = av.AudioFrame.from_ndarray(np.ascontiguousarray(sig[:, s0 : s0 + 1024]), format="fltp", layout="stereo")
            af.sample_rate, af.pts, af.time_base = 48000, s0, Fraction(1, 48000)
            for p in a.encode(af):
                c.mux(p)
        for p in a.encode():
            c.mux(p)


def opencv_peer(src: Path, out: Path, fps: float = 10.0, max_side: int = 640) -> int:
    import cv2

    out.mkdir(parents=True, exist_ok=True)
    cap = cv2.VideoCapture(str(src))
    k, n, prev = 0, 0, None
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        t = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
        tick = k / fps
        if t >= tick:
            pick = prev if prev is not None and tick - prev[0] <= t - tick else (t, frame)
            h, w = pick[1].shape[:2]
            s = max_side / max(h, w)
            img = cv2.resize(pick[1], (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(out / f"{n:06d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
            n += 1
            k += 1
        prev = (t, frame)
    cap.release()
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each; the median is reported")
    args = ap.parse_args()
    import cv2

    cv2.setNumThreads(2)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        clip = tmp / "clip1080p.mp4"
        t = time.perf_counter()
        make_clip(clip, args.seconds)
        print(f"made {args.seconds:.0f} s 1080p30 clip ({clip.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t:.1f} s")
        rows = {"xvo ingest (audio)": [], "xvo ingest (no audio)": [], "OpenCV VideoCapture loop (no audio)": []}
        frames = {}
        for r in range(args.repeat):
            for name in rows:
                out = tmp / f"out{r}-{len(rows[name])}-{hash(name) % 1000}"
                t = time.perf_counter()
                if name.startswith("xvo"):
                    res = ingest_video(clip, out, "clip", IngestOptions(fps=10, max_side=640, audio="no audio" not in name))
                    frames[name] = res.frames
                else:
                    frames[name] = opencv_peer(clip, out)
                rows[name].append(time.perf_counter() - t)
        for name, ts in rows.items():
            dt = float(np.median(ts))
            print(f"{name}: {args.seconds / dt:.2f} video s/s ({dt:.2f} s, {frames[name]} frames, median of {args.repeat})")


if __name__ == "__main__":
    main()
