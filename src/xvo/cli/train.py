"""``xvo train``: train a teacher or a student from a YAML experiment config."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a teacher or student model",
        description="Train per a YAML experiment (configs/*.yaml). Rerunning resumes from <out>/last. "
        "Multi-GPU: torchrun --nproc-per-node N -m xvo train --config C.",
    )
    p.add_argument("--config", help="experiment YAML file, or the name of a shipped one (e.g. teacher_kitti; "
                   "see configs/)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. optim.lr=5e-4 epochs=3")
    p.add_argument("--out", help="run folder (default: the config's out, else runs/<name>); the same as out=DIR")
    p.add_argument("--quiet", "--no-progress", dest="quiet", action="store_true",
                   help="no progress bar (--no-progress: its older spelling)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os

    from ..config import load_config
    from ..fileio import check_out_dir
    from ..train.config import TrainConfig, experiment_path
    from ..train.trainer import train

    cfg = load_config(TrainConfig, experiment_path(args.config) if args.config else None, args.overrides)
    if args.out is not None:
        cfg.out = str(check_out_dir(args.out))
    result = train(cfg, progress=not args.quiet)
    if os.environ.get("RANK", "0") != "0":
        return 0  # under torchrun only rank 0 reports
    epochs = f"{result.epochs} epochs" + (f" + {result.epoch_steps} steps" if result.epoch_steps else "")
    if result.trained_steps == 0:  # a rerun of a finished run: nothing trained, no losses to report
        print(f"the run is already complete ({result.steps} steps, {epochs}); model: {result.model_path} "
              "(raise epochs, max_steps or time_budget_s to train on)")
        return 0
    print(f"trained {result.steps} steps ({epochs}); loss {result.first_loss:.4f} -> "
          f"{result.last_loss:.4f}; model: {result.model_path}")
    return 0
