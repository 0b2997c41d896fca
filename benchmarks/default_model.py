"""Rebuild the model the package ships (``xvo/weights/default-vo.safetensors``), in one command:

    .venv/bin/python benchmarks/default_model.py             # train into out/default-model, evaluate
    .venv/bin/python benchmarks/default_model.py --install   # ... and copy it into src/xvo/weights/

The recipe is the learning benchmark's (benchmarks/learning.py): the synthetic ``kitti``-preset
world rendered along 1,156 slices of REAL trajectories (KITTI 00-06 and 08, nuScenes, Argoverse 2;
``--drives 4``; 19 minutes to render on 2 cores, cached in out/bench-learning/data), and its row
ROW trained for a fixed number of steps (not seconds, so that another machine trains the same
model; about 20-50 minutes on 2 cores, by how much else runs). It then reports the learning benchmark's held-out figures and the real
benchmark (benchmarks/real.py), and writes them beside the weights (figures.json), which is where
docs/model-card.md takes its figures from. Needs ../shared/data (the trajectories and real frames).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
ROW = "flow-cnn-tex-exact50-rr-hjitter-fit"
STEPS = 2000
SEED = 0
TEXTURE = True
"""Train in the learning benchmark's textured worlds (``learning.py --texture``)."""
STREETS = False
"""Half the training worlds residential streets (``learning.py --streets``)."""
DRIVES = 4
"""Training slices: 1, 2 or 4 times the recipe's 289 (``learning.py --drives``)."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--row", default=ROW, help=f"learning-benchmark row to train (default {ROW})")
    ap.add_argument("--steps", type=int, default=STEPS, help=f"training steps (default {STEPS})")
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--workers", type=int, default=2, help="rendering processes")
    ap.add_argument("--out", default=str(REPO / "out" / "default-model"))
    ap.add_argument("--texture", action=argparse.BooleanOptionalAction, default=TEXTURE,
                    help=f"the textured training worlds (default {'on' if TEXTURE else 'off'})")
    ap.add_argument("--streets", action=argparse.BooleanOptionalAction, default=STREETS,
                    help=f"half the training worlds residential streets (default {'on' if STREETS else 'off'})")
    ap.add_argument("--drives", type=int, default=DRIVES, choices=(1, 2, 4),
                    help=f"1, 2 or 4 times the recipe's 289 training slices (default {DRIVES})")
    ap.add_argument("--install", action="store_true", help="copy the weights into src/xvo/weights/ (the package)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(REPO / "benchmarks"))
    import learning

    if not (learning.SHARED / "trajectories").is_dir():
        print(f"{learning.SHARED} (real trajectories) is absent: the recipe needs them", file=sys.stderr)
        return 2
    from xvo.config import from_dict
    from xvo.geometry import relative_poses
    from xvo.layout import read_sequence
    from xvo.model import load_model
    from xvo.model.default import DEFAULT_NAME, WEIGHTS_DIR
    from xvo.train.config import TrainConfig
    from xvo.train.trainer import train

    out = Path(args.out)
    root, names, sets = learning.render(REPO / "out" / "bench-learning" / "data", args.workers, args.drives,
                                        texture=args.texture, streets=args.streets)
    preset, settings = learning.ROWS[args.row]
    cfg = from_dict(TrainConfig, {**learning.row_config(args.row, root, names), "name": DEFAULT_NAME,
                                  "out": str(out / "run"), "epochs": 100000, "max_steps": args.steps,
                                  "workers": 1, "log_every": 10, "ckpt_every": 200, "seed": args.seed},
                    where=args.row)
    t = time.perf_counter()
    res = train(cfg)
    print(f"trained {res.steps} steps in {time.perf_counter() - t:.0f} s", flush=True)
    model = load_model(res.model_path).eval()
    train_rel = np.concatenate([relative_poses(read_sequence(root, n).poses) for n in names])
    figures = {"row": args.row, "preset": preset, "settings": settings, "texture": args.texture,
               "streets": args.streets, "drives": args.drives, "steps": res.steps,
               "seed": args.seed,
               "train_sequences": len(names), "train_pairs": int(len(train_rel)),
               "test_time_mirror": model.config.test_time_mirror,
               # as a user gets it: through the model's own test-time mirror setting
               "synthetic": learning.evaluate_model(model, sets, train_rel, mirror=model.config.test_time_mirror),
               "real": learning.real_benchmark(model, out)}
    (out / "figures.json").write_text(json.dumps(figures, indent=1) + "\n")
    learning.print_figures({"eval": figures["synthetic"], "eval_mirror": {}, "real": figures["real"]})
    if args.install:
        for suffix in (".safetensors", ".json"):
            src = Path(res.model_path).with_suffix(suffix)
            shutil.copyfile(src, WEIGHTS_DIR / f"{DEFAULT_NAME}{suffix}")
        print(f"installed {WEIGHTS_DIR / DEFAULT_NAME}.safetensors (+ .json)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
