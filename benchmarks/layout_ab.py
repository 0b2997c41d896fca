"""Interleaved A/B of the memory layout: NCHW vs channels-last forward of one pair, alternately.

On a shared CPU the load drifts over minutes; alternating the two layouts round by round
compares them under the same load. Prints one JSON line per round and a summary line.

    python benchmarks/layout_ab.py --rounds 5                 # paper, 384 x 640, 1 thread
    python benchmarks/layout_ab.py --config small --rounds 10
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import torch

from xvo.model import XVO, model_config
from xvo.model.runtime import channels_last_weights, to_channels_last


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paper")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = XVO(model_config(args.config)).eval()
    h, w = net.config.input_size
    x = torch.rand(1, 6, h, w, generator=torch.Generator().manual_seed(0))
    xc = to_channels_last(x)
    times: dict[str, list[float]] = {"nchw": [], "channels_last": []}
    print(json.dumps({"info": True, "config": args.config, "threads": args.threads, "load": list(os.getloadavg()),
                      "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}), flush=True)
    with torch.inference_mode():
        ref = net(x, aux=False).pose  # warm-up
        with channels_last_weights(net):
            net(xc, aux=False)
        for r in range(args.rounds):
            t = time.perf_counter()
            net(x, aux=False)
            times["nchw"].append(time.perf_counter() - t)
            with channels_last_weights(net):  # the weights' conversion is outside the timed call
                t = time.perf_counter()
                out = net(xc, aux=False).pose
                times["channels_last"].append(time.perf_counter() - t)
            print(json.dumps({"round": r, **{k: round(v[-1], 4) for k, v in times.items()},
                              "load": round(os.getloadavg()[0], 2)}), flush=True)
    print(json.dumps({"summary": True, **{f"{k}_median_s": round(statistics.median(v), 4) for k, v in times.items()},
                      **{f"{k}_best_s": round(min(v), 4) for k, v in times.items()},
                      "max_abs_pose_diff": float((out - ref).abs().max())}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
