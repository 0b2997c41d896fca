"""Teacher inference throughput (pairs/s) at the paper resolution, CPU and (when present) GPU.

Runs the teacher (no auxiliary decoders) on random (B, 6, 384, 640) inputs for batch 1 and 8,
float32 and bfloat16 autocast, eager and torch.compile; plus the correlation layer alone
(loop over shifts vs an ``unfold`` formulation). Prints a table and optionally writes JSON.

    .venv/bin/python benchmarks/inference.py                      # CPU, all threads
    .venv/bin/python benchmarks/inference.py --device cuda --json gpu.json
    .venv/bin/python benchmarks/inference.py --config small --no-compile
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch
import torch.nn.functional as F

from xvo.model import XVO, model_config
from xvo.model.correlation import correlation


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_call(fn, device: str, warmup: int, repeats: int) -> float:
    for _ in range(warmup):
        fn()
    _sync(device)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(device)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def unfold_correlation(f1: torch.Tensor, f2: torch.Tensor, md: int) -> torch.Tensor:
    """The formulation we do NOT use: materialises (B, C, D, H, W)."""
    b, c, h, w = f1.shape
    d = 2 * md + 1
    patches = F.unfold(f2, d, padding=md).view(b, c, d * d, h, w)
    return (f1.unsqueeze(2) * patches).mean(1)


def bench_model(args) -> list[dict]:
    rows = []
    cfg = model_config(args.config)
    net = XVO(cfg).to(args.device).eval()
    h, w = cfg.input_size
    variants = [("eager", net)] if "eager" in args.modes else []
    if args.compile and "compile" in args.modes:
        try:
            variants.append(("compile", torch.compile(net)))
        except Exception as e:  # noqa: BLE001 - report, do not crash the benchmark
            rows.append({"mode": "compile", "error": f"{type(e).__name__}: {e}"})
    for mode, model in variants:
        for batch in args.batches:
            x = torch.rand(batch, 6, h, w, device=args.device)
            for precision in args.precisions:
                def run(model=model, x=x, bf16=precision == "bf16"):
                    with torch.inference_mode(), torch.autocast(args.device.split(":")[0], dtype=torch.bfloat16,
                                                                enabled=bf16):
                        return model(x, aux=False).pose
                row = {"mode": mode, "batch": batch, "precision": precision}
                try:
                    t0 = time.perf_counter()
                    run()
                    _sync(args.device)
                    row["first_call_s"] = round(time.perf_counter() - t0, 2)
                    sec = time_call(run, args.device, args.warmup, args.repeats)
                    row.update(seconds=round(sec, 4), pairs_per_s=round(batch / sec, 2))
                except Exception as e:  # noqa: BLE001
                    row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
                rows.append(row)
                print(row, flush=True)
    return rows


def bench_correlation(args) -> list[dict]:
    rows = []
    h, w = model_config(args.config).encoder_size
    for batch in args.batches:
        f1 = torch.randn(batch, 32, h, w, device=args.device)
        f2 = torch.randn(batch, 32, h, w, device=args.device)
        for name, fn in (("loop", correlation), ("unfold", unfold_correlation)):
            with torch.inference_mode():
                sec = time_call(lambda fn=fn, f1=f1, f2=f2: fn(f1, f2, 4), args.device, 1, args.repeats)
            extra = 4 * batch * 32 * 81 * h * w if name == "unfold" else 4 * batch * 32 * h * w
            rows.append({"corr": name, "batch": batch, "shape": [batch, 32, h, w], "ms": round(sec * 1e3, 2),
                         "largest_temporary_MiB": round(extra / 2**20, 1)})
            print(rows[-1], flush=True)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paper")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    p.add_argument("--no-compile", dest="compile", action="store_false")
    p.add_argument("--modes", nargs="+", default=["eager", "compile"], choices=["eager", "compile"])
    p.add_argument("--precisions", nargs="+", default=["float32", "bf16"], choices=["float32", "bf16"])
    p.add_argument("--no-correlation", dest="correlation", action="store_false")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    info = {"torch": torch.__version__, "device": args.device, "threads": torch.get_num_threads(),
            "machine": platform.machine(), "processor": platform.processor(),
            "gpu": torch.cuda.get_device_name() if args.device.startswith("cuda") else None,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "config": args.config}
    print(info, flush=True)
    result = {"info": info, "correlation": bench_correlation(args) if args.correlation else [],
              "model": bench_model(args)}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
