"""``xvo synth``: generate synthetic driving sequences with exact labels (xvo.synth)."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "synth",
        help="generate synthetic driving sequences (RGB, depth, flow, masks, poses, audio)",
        description="Render procedural road worlds in the common layout. Deterministic per --seed; "
        "rerunning skips complete sequences and redoes an interrupted one.",
    )
    p.add_argument("--preset", required=True, help="kitti, nuscenes, argoverse2 or youtube")
    p.add_argument("--sequences", type=int, default=None,
                   help="number of sequences (default 1; with a trajectory folder: one per file)")
    p.add_argument("--frames", type=int, default=None,
                   help="frames per sequence (required without --trajectory; with it: the first F poses)")
    p.add_argument("--scale", type=float, default=0.25, help="resolution scale of the preset (default 0.25)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="dataset root to write (sequences/, poses/)")
    p.add_argument("--trajectory", default=None,
                   help="KITTI/TUM trajectory file, or a folder of them, to drive along (written back exactly)")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    p.add_argument("--no-sensor", action="store_true", help="no sensor effects (noise, blur, exposure, ...)")
    p.add_argument("--no-audio", action="store_true", help="do not write audio.wav")
    p.add_argument("--exact", action="store_true", help="also write float32 .npy depth and flow")
    p.add_argument("--time-of-day", choices=("day", "dusk", "night"), default=None)
    p.add_argument("--weather", choices=("clear", "overcast", "rain", "fog"), default=None)
    p.add_argument("--workers", type=int, default=1,
                   help="sequences rendered in parallel processes (default 1; up to the CPU cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from ..synth import generate

    if args.frames is None and args.trajectory is None:
        raise InputError("--frames is required without --trajectory")
    if args.sequences is not None and args.sequences < 1:
        raise InputError(f"--sequences must be at least 1, got {args.sequences}")
    if args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise InputError(f"--device {args.device}: no CUDA device available")
    names = generate(
        args.preset, args.sequences, args.frames, args.scale, args.seed, args.out, args.trajectory,
        show_progress=not args.quiet, workers=args.workers, device=args.device, sensor=not args.no_sensor,
        exact=args.exact, audio=not args.no_audio, time_of_day=args.time_of_day, weather=args.weather,
    )
    print(f"{len(names)} sequence(s) in {args.out}: {', '.join(names)}")
    return 0
