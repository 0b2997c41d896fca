"""Interleaved A/B of the memory layout: NCHW vs channels-last, alternately, for the forward of
one pair (inference) or a training step (``--train``: forward, backward and AdamW of a batch,
the stage-1 encoder frozen as in the CPU teacher recipe).

On a shared CPU the load drifts over minutes; alternating the two layouts round by round
compares them under the same load. Prints one JSON line per round and a summary line.

    python benchmarks/layout_ab.py --rounds 5                 # paper, 384 x 640, 1 thread
    python benchmarks/layout_ab.py --config small --rounds 10
    python benchmarks/layout_ab.py --config small --train --batch 32 --rounds 6
    python benchmarks/layout_ab.py --config small --train --batch 16 --size 48x80 --rounds 10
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
    p.add_argument("--train", action="store_true", help="time training steps instead of inference")
    p.add_argument("--batch", type=int, default=32, help="--train: pairs a step (default 32)")
    p.add_argument("--size", default=None, help="--train: input HxW (default: the config's)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.train:
        return train_ab(args)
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


def train_ab(args) -> int:
    """Two identical models, one per layout, each with its own AdamW, stepped alternately."""
    from xvo.train.trainer import freeze

    overrides = [f"input_size=[{args.size.replace('x', ',')}]"] if args.size else []
    nets, opts = {}, {}
    for layout in ("nchw", "channels_last"):
        torch.manual_seed(0)
        net = XVO(model_config(args.config, overrides=overrides)).train()
        if hasattr(net, "encoder"):
            freeze(net, ["encoder.stage1"])
        if layout == "channels_last":
            net.to(memory_format=torch.channels_last)
        nets[layout] = net
        opts[layout] = torch.optim.AdamW([q for q in net.parameters() if q.requires_grad], 1e-4)
    h, w = nets["nchw"].config.input_size
    x = torch.rand(args.batch, 6, h, w, generator=torch.Generator().manual_seed(0))
    inputs = {"nchw": x, "channels_last": to_channels_last(x)}

    def step(layout: str) -> float:
        out = nets[layout](inputs[layout], aux=False)
        loss = out.pose.square().mean() + out.fisher.square().mean()
        opts[layout].zero_grad(set_to_none=True)
        loss.backward()
        opts[layout].step()
        return float(loss)

    print(json.dumps({"info": True, "mode": "train", "config": args.config, "batch": args.batch, "size": [h, w],
                      "threads": args.threads, "load": list(os.getloadavg()),
                      "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}), flush=True)
    first = {k: step(k) for k in nets}  # warm-up (oneDNN picks its kernels); the same loss
    times: dict[str, list[float]] = {k: [] for k in nets}
    for r in range(args.rounds):
        for layout in nets:
            t = time.perf_counter()
            step(layout)
            times[layout].append(time.perf_counter() - t)
        print(json.dumps({"round": r, **{k: round(v[-1], 4) for k, v in times.items()},
                          "load": round(os.getloadavg()[0], 2)}), flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(json.dumps({"summary": True, **{f"{k}_median_s": round(v, 4) for k, v in med.items()},
                      "speedup": round(med["nchw"] / med["channels_last"], 3),
                      "first_loss_rel_diff": abs(first["nchw"] - first["channels_last"]) / abs(first["nchw"])}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
