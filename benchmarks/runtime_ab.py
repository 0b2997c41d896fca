"""Interleaved A/B of the runtime settings: memory layout (NCHW vs channels-last) or precision
(float32 vs bf16 autocast), alternately, for the forward of one pair (inference) or a training
step (``--train``: forward, backward and AdamW of a batch, the stage-1 encoder frozen as in the
CPU teacher recipe).

On a shared CPU the load drifts over minutes; alternating the two settings round by round
compares them under the same load. Prints one JSON line per round and a summary line.

    python benchmarks/runtime_ab.py --rounds 5                 # layout: paper, 384 x 640, 1 thread
    python benchmarks/runtime_ab.py --config small --rounds 10
    python benchmarks/runtime_ab.py --config small --train --batch 32 --rounds 6
    python benchmarks/runtime_ab.py --config small --train --batch 16 --size 48x80 --rounds 10
    python benchmarks/runtime_ab.py --compare precision --threads 2 --rounds 5           # bf16 vs float32
    python benchmarks/runtime_ab.py --compare precision --config flow-cnn --train --batch 32 --threads 2

``--compare precision`` runs each precision in the layout the default path picks for it
(:func:`xvo.model.runtime.use_channels_last` for inference; for training
:func:`xvo.model.runtime.train_channels_last`: channels-last on the CPU, except bf16 with dilated
convolutions), the model's head in float32 as the default path runs it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import time

import torch

from xvo.model import build_model, model_config
from xvo.model.runtime import (
    channels_last_weights,
    cpu_description,
    to_channels_last,
    train_channels_last,
    use_channels_last,
)


def _variants(args, input_size, model=None) -> dict[str, tuple[bool, torch.dtype | None]]:
    """name -> (channels-last, autocast dtype or None)."""
    if args.compare == "layout":
        return {"nchw": (False, None), "channels_last": (True, None)}
    if args.train:  # each precision in the layout training picks for it
        return {p: (train_channels_last("auto", "cpu", p, model), dtype)
                for p, dtype in (("float32", None), ("bf16", torch.bfloat16))}
    layout = use_channels_last("cpu", input_size)
    return {"float32": (layout, None), "bf16": (layout, torch.bfloat16)}


def _autocast(dtype: torch.dtype | None) -> contextlib.AbstractContextManager:
    return torch.autocast("cpu", dtype=dtype) if dtype is not None else contextlib.nullcontext()


def _info(args, **extra) -> None:
    print(json.dumps({"info": True, "compare": args.compare, "config": args.config, "threads": args.threads, **extra,
                      "cpu": cpu_description(), "torch": torch.__version__, "load": list(os.getloadavg()),
                      "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}), flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paper")
    p.add_argument("--compare", choices=("layout", "precision"), default="layout")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--train", action="store_true", help="time training steps instead of inference")
    p.add_argument("--batch", type=int, default=32, help="--train: pairs a step (default 32)")
    p.add_argument("--size", default=None, help="input HxW (default: the config's)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.train:
        return train_ab(args)
    overrides = [f"input_size=[{args.size.replace('x', ',')}]"] if args.size else []
    torch.manual_seed(0)
    net = build_model(model_config(args.config, overrides=overrides)).eval()
    h, w = net.config.input_size
    x = torch.rand(1, 6, h, w, generator=torch.Generator().manual_seed(0))
    variants = _variants(args, (h, w))
    times: dict[str, list[float]] = {k: [] for k in variants}
    outs: dict[str, torch.Tensor] = {}

    def forward(name: str) -> float:
        layout, dtype = variants[name]
        with channels_last_weights(net, layout):  # the weights' conversion is outside the timed call
            xin = to_channels_last(x) if layout else x
            t = time.perf_counter()
            with _autocast(dtype):
                outs[name] = net(xin, aux=False).pose.float()
            return time.perf_counter() - t

    _info(args, size=[h, w])
    with torch.inference_mode():
        for name in variants:  # warm-up
            forward(name)
        for r in range(args.rounds):
            for name in variants:
                times[name].append(forward(name))
            print(json.dumps({"round": r, **{k: round(v[-1], 4) for k, v in times.items()},
                              "load": round(os.getloadavg()[0], 2)}), flush=True)
    a, b = variants
    med = {k: statistics.median(v) for k, v in times.items()}
    print(json.dumps({"summary": True, **{f"{k}_median_s": round(v, 4) for k, v in med.items()},
                      **{f"{k}_best_s": round(min(v), 4) for k, v in times.items()},
                      "speedup": round(med[a] / med[b], 3),
                      "max_abs_pose_diff": float((outs[b] - outs[a]).abs().max())}), flush=True)
    return 0


def train_ab(args) -> int:
    """Two identical models, one per setting, each with its own AdamW, stepped alternately."""
    from xvo.train.setup import freeze

    overrides = [f"input_size=[{args.size.replace('x', ',')}]"] if args.size else []
    torch.manual_seed(0)
    probe = build_model(model_config(args.config, overrides=overrides))
    h, w = probe.config.input_size
    variants = _variants(args, (h, w), probe)
    nets, opts = {}, {}
    for name, (layout, _) in variants.items():
        torch.manual_seed(0)
        net = build_model(model_config(args.config, overrides=overrides)).train()
        if hasattr(net, "encoder"):
            freeze(net, ["encoder.stage1"])
        if layout:
            net.to(memory_format=torch.channels_last)
        nets[name] = net
        opts[name] = torch.optim.AdamW([q for q in net.parameters() if q.requires_grad], 1e-4)
    x = torch.rand(args.batch, 6, h, w, generator=torch.Generator().manual_seed(0))

    def step(name: str) -> float:
        layout, dtype = variants[name]
        with _autocast(dtype):
            out = nets[name](to_channels_last(x) if layout else x, aux=False)
        loss = out.pose.float().square().mean() + out.fisher.float().square().mean()
        opts[name].zero_grad(set_to_none=True)
        loss.backward()
        opts[name].step()
        return float(loss.detach())

    _info(args, mode="train", batch=args.batch, size=[h, w])
    first = {k: step(k) for k in nets}  # warm-up (oneDNN picks its kernels)
    times: dict[str, list[float]] = {k: [] for k in nets}
    for r in range(args.rounds):
        for name in nets:
            t = time.perf_counter()
            step(name)
            times[name].append(time.perf_counter() - t)
        print(json.dumps({"round": r, **{k: round(v[-1], 4) for k, v in times.items()},
                          "load": round(os.getloadavg()[0], 2)}), flush=True)
    a, b = nets
    med = {k: statistics.median(v) for k, v in times.items()}
    print(json.dumps({"summary": True, **{f"{k}_median_s": round(v, 4) for k, v in med.items()},
                      "speedup": round(med[a] / med[b], 3),
                      "first_loss_rel_diff": abs(first[a] - first[b]) / abs(first[a])}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
