"""Memory of the live odometry (xvo.stream.Odometry) over a long stream: one JSON line per checkpoint.

Pushes ``--frames`` frames (default 10,000) through a small network at a low resolution and
records, every ``--every`` frames, the resident memory (MiB), the number of live tensors and
the mean latency so far. Constant memory means flat ``rss_mib`` and ``tensors`` after the
first checkpoint.

    python benchmarks/stream_memory.py                      # 10,000 frames, ~4-8 min on 1 CPU thread
    python benchmarks/stream_memory.py --frames 2000 --every 500
"""

from __future__ import annotations

import argparse
import gc
import json
import resource
import sys
import time
import warnings

import numpy as np
import torch

from xvo.model import build_model, model_config
from xvo.stream import Odometry

TINY = ["input_size=[48,80]", "encoder.md1=1", "encoder.dense=[8,8]", "encoder.context=[8]", "transformer.depth=1",
        "encoder.pyramid=[4,4,4,4,4,4]"]


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def live_tensors() -> int:
    gc.collect()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sum(1 for o in gc.get_objects() if isinstance(o, torch.Tensor))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=10_000)
    p.add_argument("--every", type=int, default=1000)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = build_model(model_config("small", overrides=TINY)).eval()
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (32, 36, 60, 3), dtype=np.uint8)
    print(json.dumps({"info": True, "config": "small + " + " ".join(TINY), "frames": args.frames,
                      "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                      "load": list(__import__("os").getloadavg()), "threads": args.threads}), flush=True)
    t0 = time.perf_counter()
    with Odometry(net) as odo:
        for k in range(args.frames):
            step = odo.push(frames[k % len(frames)], t=k / 10)
            if (k + 1) % args.every == 0:
                print(json.dumps({"frames": k + 1, "rss_mib": round(rss_mib(), 2), "tensors": live_tensors(),
                                  "mean_latency_ms": round(1e3 * odo.latency["mean_s"], 2),
                                  "max_latency_ms": round(1e3 * odo.latency["max_s"], 2),
                                  "elapsed_s": round(time.perf_counter() - t0, 1),
                                  "x_m": round(float(step.pose[0, 3]), 4)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
