"""Benchmark of ``xvo synth``: frames per second with all outputs, and ground-truth accuracy.

    .venv/bin/python benchmarks/synth.py                       # kitti and nuscenes, scale 0.25
    .venv/bin/python benchmarks/synth.py --presets kitti nuscenes argoverse2 youtube --frames 200

Per preset it writes full sequences (RGB with sensor effects, depth, mask, flow, poses, times,
calib, audio) with :func:`xvo.synth.generate_sequence` into a temporary folder and reports
- end-to-end frames/s (scene building, rendering, sensor, PNG writing and audio included),
- the per-frame split render / sensor / write (measured separately, in-process),
- the aggregate rate with ``--workers`` processes (one sequence each),
- the ground truth: max |flow - depth reprojection| on static pixels (px) and the mean
  photometric error of warping frame t+1 by the flow onto frame t on static, unoccluded
  pixels (0-255, sensor effects off, daylight).
The CPU may be shared with other jobs: the load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))


def _stage_split(preset: str, scale: float, seed: int, frames: int) -> dict:
    from xvo.layout import SequencePaths
    from xvo.synth import build_scene
    from xvo.synth.generate import _write_frame

    sc = build_scene(preset, frames, scale, seed)
    with tempfile.TemporaryDirectory() as d:
        sp = SequencePaths(Path(d), "00")
        for p in (sp.image_dir, sp.depth_dir, sp.mask_dir, sp.flow_dir):
            p.mkdir(parents=True)
        tr = ts = tw = 0.0
        for i in range(frames):
            a = time.perf_counter()
            fr = sc.renderer.render(i)
            b = time.perf_counter()
            img = sc.sensor(fr.linear, i, fr.flow)
            c = time.perf_counter()
            flow = fr.flow.numpy() if fr.flow is not None else None
            valid = fr.flow_valid.numpy() if fr.flow_valid is not None else None
            _write_frame(sp, i, img, fr.depth.numpy(), fr.mask.numpy(), flow, valid, False)
            tr, ts, tw = tr + b - a, ts + c - b, tw + time.perf_counter() - c
    return {"render_ms": 1e3 * tr / frames, "sensor_ms": 1e3 * ts / frames, "write_ms": 1e3 * tw / frames,
            "time_of_day": sc.settings.time_of_day, "weather": sc.settings.weather,
            "size": [sc.settings.width, sc.settings.height], "primitives": int(sc.world.num_prims)}


def _accuracy(preset: str, scale: float, seeds: list[int], pairs: int = 4) -> dict:
    from synth.conftest import reproject_static
    from synth.test_ground_truth import _rel, photometric_error
    from xvo.synth import build_scene

    flow_err, photo, base = [], [], []
    for seed in seeds:
        sc = build_scene(preset, pairs + 1, scale, seed=seed, sensor=False, time_of_day="day", weather="clear")
        frames = [sc.renderer.render(i) for i in range(pairs + 1)]
        for i in range(pairs):
            fr = frames[i]
            d = fr.depth.double().numpy()
            st = (fr.mask.numpy() == 0) & (d > 0) & fr.flow_valid.numpy()
            rep, _ = reproject_static(d, sc.settings.K, _rel(sc.path.poses, i))
            flow_err.append(float(np.abs(rep - fr.flow.double().numpy())[st].max()))
            e, b, _ = photometric_error(sc, frames, i)
            photo.append(e)
            base.append(b)
    return {"flow_reprojection_max_px": max(flow_err), "photometric_mean": float(np.mean(photo)),
            "photometric_no_flow": float(np.mean(base))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["kitti", "nuscenes"])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--scale", type=float, default=0.25)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args()
    torch.set_num_threads(1)

    from xvo.synth import generate, generate_sequence

    results = {"load_average_start": os.getloadavg()[0], "torch": torch.__version__, "presets": {}}
    for preset in args.presets:
        r: dict = {"runs": []}
        for seed in args.seeds:
            with tempfile.TemporaryDirectory() as d:
                t0, c0 = time.perf_counter(), time.process_time()
                generate_sequence(preset, args.frames, args.scale, seed, d, "00")
                dt, dc = time.perf_counter() - t0, time.process_time() - c0
            split = _stage_split(preset, args.scale, seed, min(args.frames, 30))
            # CPU seconds (all threads of this process) per frame: less sensitive to other jobs.
            r["runs"].append({"seed": seed, "fps": args.frames / dt, "fps_cpu": args.frames / dc, **split})
        r["fps_mean"] = float(np.mean([x["fps"] for x in r["runs"]]))
        r["fps_cpu_mean"] = float(np.mean([x["fps_cpu"] for x in r["runs"]]))
        if args.workers > 1:
            with tempfile.TemporaryDirectory() as d:
                t0 = time.perf_counter()
                generate(preset, args.workers, args.frames, args.scale, 0, d, show_progress=False,
                         workers=args.workers)
                r["fps_workers"] = args.workers * args.frames / (time.perf_counter() - t0)
        r.update(_accuracy(preset, args.scale, args.seeds))
        results["presets"][preset] = r
        print(json.dumps({preset: r}, indent=1), flush=True)
    results["load_average_end"] = os.getloadavg()[0]
    print(f"load average: start {results['load_average_start']:.2f}, end {results['load_average_end']:.2f}")
    print(f"\n| preset | size | frames/s (1 process) | frames per CPU-second | frames/s ({args.workers} workers) | "
          "render / sensor / write ms | flow vs reprojection max px | photometric error (no-flow baseline) |")
    print("|---|---|---|---|---|---|---|---|")
    for preset, r in results["presets"].items():
        ms = " ; ".join(f"{x['render_ms']:.0f} / {x['sensor_ms']:.0f} / {x['write_ms']:.0f} ({x['time_of_day']}, {x['weather']})"
                        for x in r["runs"])
        w, h = r["runs"][0]["size"]
        print(f"| {preset} | {w}x{h} | {r['fps_mean']:.1f} | {r['fps_cpu_mean']:.1f} | {r.get('fps_workers', float('nan')):.1f} | {ms} | "
              f"{r['flow_reprojection_max_px']:.1e} | {r['photometric_mean']:.2f} ({r['photometric_no_flow']:.2f}) |")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
