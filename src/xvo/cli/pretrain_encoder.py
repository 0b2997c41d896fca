"""``xvo pretrain-encoder``: train the flow encoder on the synthetic world's exact optical flow."""

from __future__ import annotations

import argparse

from ._options import config_from_flags


def register(sub: argparse._SubParsersAction) -> None:
    from ..train.config import PretrainConfig  # not train.pretrain: that imports torch

    d = PretrainConfig()
    p = sub.add_parser(
        "pretrain-encoder",
        help="flow pre-training of the encoder (the role of MaskFlownet's weights); renders its own data",
        description="Render procedural drives of every synthetic preset (reused when present) and train "
        "the model preset's flow encoder on their exact optical flow. The result starts a teacher "
        "with `init_encoder: FILE` in its training config; the shipped small encoder is this command's "
        "output with its defaults.",
    )
    p.add_argument("--preset", default=d.preset, help=f"model preset whose encoder is trained (default {d.preset})")
    p.add_argument("--out", default=d.out, help=f"encoder weights to write (default {d.out}; + .json summary)")
    p.add_argument("--data", default=d.data, help=f"where the flow data is rendered / reused (default {d.data})")
    p.add_argument("--sequences", type=int, default=d.sequences_per_preset,
                   help=f"procedural sequences per synthetic preset (default {d.sequences_per_preset})")
    p.add_argument("--frames", type=int, default=d.frames, help=f"frames per sequence (default {d.frames})")
    p.add_argument("--steps", type=int, default=d.steps, help=f"optimiser steps (default {d.steps})")
    p.add_argument("--batch", type=int, default=d.batch_size, help=f"batch size (default {d.batch_size})")
    p.add_argument("--lr", type=float, default=d.lr, help=f"peak learning rate, one-cycle (default {d.lr})")
    p.add_argument("--budget", type=float, default=None, help="stop after this many seconds of training")
    p.add_argument("--seed", type=int, default=d.seed, help=f"seed of the rendered drives and the training (default {d.seed})")
    p.add_argument("--workers", type=int, default=d.workers, help="rendering and loading processes")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


FLAGS = {"sequences_per_preset": "--sequences", "frames": "--frames", "steps": "--steps", "batch_size": "--batch",
         "lr": "--lr", "seed": "--seed", "workers": "--workers", "time_budget_s": "--budget"}
"""The flag of each PretrainConfig field set from the command line (errors name the flag)."""


def run(args: argparse.Namespace) -> int:
    from ..train.pretrain import PretrainConfig, pretrain_encoder

    cfg = config_from_flags(PretrainConfig, FLAGS, preset=args.preset, out=args.out, data=args.data,
                            sequences_per_preset=args.sequences, frames=args.frames, steps=args.steps,
                            batch_size=args.batch, lr=args.lr, seed=args.seed, workers=args.workers,
                            time_budget_s=args.budget)
    s = pretrain_encoder(cfg, progress=not args.quiet)
    print(f"encoder {args.out}: {s['steps']} steps on {s['pairs']} pairs in {s['train_s']:.0f} s "
          f"(+ {s['render_s']:.0f} s rendering); flow EPE {s['epe']:.3f} px at 1/4 "
          f"(stage 1 {s['epe_stage1']:.3f}, zero flow {s['epe_zero_flow']:.3f})")
    return 0
