"""``xvo demo``: the whole pipeline on a CPU, with no data and no weights to download.

1. renders synthetic driving sequences (KITTI-like camera, exact poses; the speed changes
   within and between drives: stops, accelerations, turns),
2. trains a pose network on them for a fixed time: the ``plain-cnn`` peer by default (what
   learns motion on a CPU budget), or ``--model small`` (the XVO small teacher, from the
   flow-pretrained encoder shipped with xvo),
3. predicts a long held-out drive's trajectory with per-frame uncertainty,
4. evaluates it (no alignment: metric scale), plots it, and prints a verdict against the
   constant-motion baseline (the training mean step for every pair),
5. predicts a REAL clip with ground truth (the real KITTI 07 frames of ../shared/data when that
   folder is there, or ``--real-clip FOLDER --real-gt FILE``) with the demo's model and the shipped
   default model, and prints their real figures beside the synthetic ones.

Every step is resumable: rerunning the command reuses what is already there. Defaults take
about 15 minutes on 2 CPU cores; ``--quick`` about 2-4.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ..train.demo import DemoConfig

    d = DemoConfig()
    p = sub.add_parser(
        "demo",
        help="synthesise data, train a pose network, predict, evaluate against a baseline (no data needed)",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument("--out", default=d.out, help=f"output folder (default {d.out})")
    p.add_argument("--quick", action="store_true",
                   help="CI size: 48 short drives, 500 training steps of a half-width CNN at 64x112 (2-4 min)")
    p.add_argument("--train-sequences", type=int, default=None, help=f"training drives (default {d.train_sequences})")
    p.add_argument("--frames", type=int, default=None, help=f"frames per training drive (default {d.frames})")
    p.add_argument("--test-frames", type=int, default=None, help=f"frames of the held-out drive (default {d.test_frames})")
    p.add_argument("--scale", type=float, default=None, help=f"resolution scale of the kitti preset (default {d.scale})")
    p.add_argument("--budget", type=float, default=None, help=f"training seconds (default {d.budget_s:.0f})")
    p.add_argument("--batch", type=int, default=None, help=f"batch size (default {d.batch_size})")
    p.add_argument("--model", default=None, help="model preset: plain-cnn (default), small or small-paper")
    p.add_argument("--seed", type=int, default=None, help=f"seed of the drives and the training (default {d.seed})")
    p.add_argument("--device", default=None, help="auto (default), cpu or cuda")
    p.add_argument("--real-clip", metavar="FOLDER",
                   help="a real clip to predict too: a folder of frames at 10 fps (default: the real KITTI 07 frames "
                        "of ../shared/data when present)")
    p.add_argument("--real-gt", metavar="FILE", help="the real clip's ground-truth trajectory (KITTI or TUM file)")
    p.add_argument("--quiet", action="store_true", help="no progress bars (the stage lines and the verdict still print)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from ..train.demo import DemoConfig, run_demo

    given = {"train_sequences": args.train_sequences, "frames": args.frames, "test_frames": args.test_frames,
             "scale": args.scale, "budget_s": args.budget, "batch_size": args.batch, "model": args.model,
             "seed": args.seed, "device": args.device, "out": args.out, "real_clip": args.real_clip,
             "real_gt": args.real_gt}
    given = {k: v for k, v in given.items() if v is not None}
    cfg = DemoConfig.quick(**given) if args.quick else DemoConfig(**given)
    if args.budget is not None and args.quick:
        cfg.steps = None  # an explicit budget replaces the quick variant's step count
    if (cfg.train_sequences < 1 or cfg.frames < 2 or cfg.test_frames < 10 or cfg.batch_size < 1
            or (cfg.budget_s is not None and not 0 < cfg.budget_s <= 1e6)):
        raise InputError("demo needs --train-sequences >= 1, --frames >= 2, --test-frames >= 10, "
                         "--budget in (0, 1e6] seconds and --batch >= 1")
    run_demo(cfg, progress=not args.quiet)
    return 0
