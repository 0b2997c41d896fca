"""The correlation (cost volume) alone: tiled matrix products against the multiply-and-sum loop.

    .venv/bin/python benchmarks/correlation.py                 # the paper teacher's five levels, md 4
    .venv/bin/python benchmarks/correlation.py --threads 1 --repeats 20

``xvo.model.correlation.correlation`` runs as tiled matrix products (inference and training
forward); ONNX tracing takes the loop over the (2 md + 1)^2 shifts (``_correlation_loop``), which
every correlation ran before. Per feature-map shape of the ``paper`` teacher at 384 x 640
(channels-last, batch 1, as the default CPU path runs them), in float32 and bf16: milliseconds of
each and the largest difference from the float32 loop. One JSON line per shape and dtype.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

SHAPES = [(1, 32, 96, 160), (1, 64, 48, 80), (1, 96, 24, 40), (1, 128, 12, 20), (1, 196, 6, 10)]
"""(B, C, H, W) of the stage-1 pyramid levels 2-6 at 384 x 640."""


def _time(fn, a: torch.Tensor, b: torch.Tensor, md: int, repeats: int) -> float:
    fn(a, b, md)
    t = time.perf_counter()
    for _ in range(repeats):
        fn(a, b, md)
    return (time.perf_counter() - t) / repeats


def main(argv: list[str] | None = None) -> int:
    from xvo.model.correlation import _correlation_loop, correlation
    from xvo.model.runtime import cpu_description

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--md", type=int, default=4)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(json.dumps({"info": True, "torch": torch.__version__, "cpu": cpu_description(), "threads": args.threads}))
    g = torch.Generator().manual_seed(0)
    for shape in SHAPES:
        f1, f2 = (torch.randn(shape, generator=g).contiguous(memory_format=torch.channels_last) for _ in range(2))
        reference = _correlation_loop(f1, f2, args.md)
        for dtype in (torch.float32, torch.bfloat16):
            a, b = f1.to(dtype), f2.to(dtype)
            with torch.inference_mode():
                loop_s = _time(_correlation_loop, a, b, args.md, args.repeats)
                tiled_s = _time(correlation, a, b, args.md, args.repeats)
                diff = {name: float((out.float() - reference).abs().max()) for name, out in
                        (("loop", _correlation_loop(a, b, args.md)), ("tiled", correlation(a, b, args.md)))}
            print(json.dumps({"shape": list(shape), "dtype": str(dtype).removeprefix("torch."),
                              "loop_ms": round(loop_s * 1e3, 3), "tiled_ms": round(tiled_s * 1e3, 3),
                              "speedup": round(loop_s / tiled_s, 2), "max_diff_loop": diff["loop"],
                              "max_diff_tiled": diff["tiled"]}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
