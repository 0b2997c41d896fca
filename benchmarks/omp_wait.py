"""Inference speed of the small teacher with OpenMP threads spinning or sleeping while they wait.

Runs ``predict_frames`` on 80 synthetic-looking frames in a fresh process per policy, with an
optional busy process beside it (a CPU shared with another job), and prints frames/s.

    .venv/bin/python benchmarks/omp_wait.py --busy 1
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import subprocess
import sys
import time

CHILD = r"""
import time, numpy as np, torch
from xvo.model import XVO, build_model, model_config
from xvo.infer import predict_frames
torch.manual_seed(0)
m = build_model(model_config("small")).eval()
rng = np.random.default_rng(0)
base = rng.integers(0, 255, (188, 620 + 160, 3), dtype=np.uint8)
frames = [np.ascontiguousarray(base[:, 2 * k : 2 * k + 620]) for k in range(80)]
predict_frames(m, frames[:9])
t = time.perf_counter()
predict_frames(m, frames)
print(f"{80 / (time.perf_counter() - t):.1f}")
"""


def _spin(stop) -> None:
    while not stop.is_set():
        pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--busy", type=int, default=1, help="busy processes beside the measurement")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    stop = mp.Event()
    hogs = [mp.Process(target=_spin, args=(stop,)) for _ in range(args.busy)]
    for h in hogs:
        h.start()
    try:
        for policy in ("ACTIVE", "PASSIVE"):
            env = {**os.environ, "OMP_WAIT_POLICY": policy, "OMP_NUM_THREADS": str(args.threads)}
            t0 = time.perf_counter()
            out = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, check=True)
            print(f"OMP_WAIT_POLICY={policy:7s} threads={args.threads} busy={args.busy}: "
                  f"{out.stdout.strip()} frames/s  (process {time.perf_counter() - t0:.1f} s)")
    finally:
        stop.set()
        for h in hogs:
            h.join()


if __name__ == "__main__":
    main()
