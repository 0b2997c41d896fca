"""Does the `paper` preset, on the paper's optimiser, keep its output input-dependent?

    .venv/bin/python benchmarks/paper_health.py               # 40 steps, batch 2, 384 x 640
    .venv/bin/python benchmarks/paper_health.py --steps 20

A short run of the full-size network on synthetic KITTI-like drives (procedural, speed
changing within each drive) at the paper's input size, with the paper's head (FC -> tanh,
raw targets) and the paper's optimiser (SGD, Nesterov momentum 0.9, lr 1e-3), next to the
same network on the project's old demo optimiser (AdamW 3e-4). The health monitor's figures
(prediction spread over the batch / label spread, saturated tanh units, gradient norms per
module) are printed per logging window and written to ``out/paper-health/results.json``. Too
short to learn: it shows whether the output still depends on the input (spread well above 0,
tanh not saturated), which is what the collapse destroyed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "out" / "paper-health"))
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--batch", type=int, default=2)
    args = ap.parse_args(argv)

    from xvo.config import from_dict
    from xvo.fileio import write_json_atomic
    from xvo.synth.jobs import procedural_jobs, render_jobs
    from xvo.train.config import TrainConfig
    from xvo.train.trainer import train

    out = Path(args.out)
    names = render_jobs(procedural_jobs("d", 6, 20, 3), out / "data", 0.5, workers=2)
    settings = {
        "paper-sgd": {"optim": {"name": "sgd", "lr": 1e-3, "momentum": 0.9, "nesterov": True, "lr_decay": 0.99}},
        "paper-adamw-3e-4": {"optim": {"name": "adamw", "lr": 3e-4, "lr_decay": 1.0, "grad_clip": 5.0}},
    }
    results = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "steps": args.steps,
               "batch": args.batch, "runs": {}}
    for name, s in settings.items():
        cfg = from_dict(TrainConfig, {"name": name, "out": str(out / "runs" / name), "model": "paper",
                                      "data": [{"root": str(out / "data"), "seqs": names}], "epochs": 1000,
                                      "max_steps": args.steps, "batch_size": args.batch, "workers": 2,
                                      "log_every": 5, "ckpt_every": 0, "collapse_start_step": 10, **s}, where=name)
        t = time.perf_counter()
        res = train(cfg)
        log = [json.loads(r) for r in (out / "runs" / name / "log.jsonl").read_text().splitlines()]
        windows = [{k: v for k, v in r.items() if k.startswith(("step", "health/", "loss/vo"))} for r in log
                   if "loss/total" in r]
        results["runs"][name] = {"seconds": time.perf_counter() - t, "collapse": res.health["collapse"],
                                 "windows": windows}
        print(f"{name}: {res.steps} steps in {time.perf_counter() - t:.0f} s; collapse: {res.health['collapse']}")
        for w in windows:
            print("   step {step:3d}  spread {sp:.3f}  saturated {sat:.3f}  grad encoder {ge:.3g}  head {gh:.3g}".format(
                step=w["step"], sp=w.get("health/spread", float("nan")), sat=w["health/saturated"],
                ge=w.get("health/grad/encoder", float("nan")), gh=w.get("health/grad/head", float("nan"))))
        write_json_atomic(out / "results.json", results, allow_nan=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
