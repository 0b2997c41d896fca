"""``xvo synth``: generate synthetic driving sequences with exact labels (xvo.synth)."""

from __future__ import annotations

import argparse

MAX_FRAMES = 1_000_000
"""Frames of one synthetic sequence at most (a day of driving at 10 Hz is 864,000)."""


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
    p.add_argument("--seed", type=int, default=0, help="seed of the worlds and drives (default 0; same seed, same data)")
    p.add_argument("--out", required=True, help="dataset root to write (sequences/, poses/)")
    p.add_argument("--trajectory", default=None,
                   help="KITTI/TUM trajectory file, or a folder of them, to drive along (written back exactly)")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    p.add_argument("--no-sensor", action="store_true", help="no sensor effects (noise, blur, exposure, ...)")
    p.add_argument("--no-audio", action="store_true", help="do not write audio.wav")
    p.add_argument("--exact", action="store_true", help="also write float32 .npy depth and flow")
    p.add_argument("--time-of-day", choices=("day", "dusk", "night"), default=None,
                   help="lighting of every sequence (default: drawn per sequence from the preset's mix)")
    p.add_argument("--weather", choices=("clear", "overcast", "rain", "fog"), default=None,
                   help="weather of every sequence (default: drawn per sequence from the preset's mix)")
    p.add_argument("--traffic-scale", type=float, default=1.0,
                   help="moving vehicles and pedestrians relative to the preset's (default 1; 0: none, 3: busy)")
    p.add_argument("--crossings-per-km", type=float, default=None, metavar="RATE",
                   help="with --trajectory: intersections per km of road, a Poisson draw for any path length "
                        "(default: the original rule, one per whole 250 m of the world, so a short or slow "
                        "path gets none)")
    p.add_argument("--texture", type=float, default=0.0, metavar="CONTRAST",
                   help="fine surface detail (asphalt grain, stains, wall detail) over every material: 0 the "
                        "flat-coloured world (default), 1 about as contrasted as real frames")
    p.add_argument("--street", choices=("avenue", "street"), default="avenue",
                   help="the road: avenue (default), two lanes each way, the far side 12-18 m away; street, one "
                        "lane each way with parking on both sides, as in residential streets")
    p.add_argument("--workers", type=int, default=1,
                   help="sequences rendered in parallel processes (default 1; up to the CPU cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


# The world is built along the camera path: a path beyond these bounds cannot be rendered in any
# reasonable time (a 100 km jump between two poses runs for hours), so it is refused up front.
MAX_COORDINATE_M = 1e5
MAX_STEP_M = 50.0  # per frame: 500 m/s at 10 Hz
MAX_PATH_M = 20_000.0  # four times KITTI's longest sequence


def check_device(name: str) -> str:
    """``--device``: cpu, cuda or cuda:N (with that GPU present); returns the name."""
    import torch

    from ..errors import InputError

    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        raise InputError(f"--device {name!r}: unknown device (use cpu, cuda or cuda:N)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"--device {name}: no CUDA device available")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise InputError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type != "cpu":
        raise InputError(f"--device {name!r}: xvo synth renders on cpu or cuda")
    return name


def check_drivable(poses, path) -> None:
    """Refuse a camera path the synthetic world cannot be built along (far-off coordinates,
    jumps, or too long), naming the file and the pose."""
    import numpy as np

    from ..errors import InputError

    t = np.asarray(poses)[:, :3, 3]
    far = np.nonzero(np.abs(t).max(1) > MAX_COORDINATE_M)[0]
    if far.size:
        raise InputError(f"pose {int(far[0])}: position {t[far[0]].tolist()} lies beyond {MAX_COORDINATE_M:g} m "
                         "of the origin (the synthetic world is built along the path)", path)
    step = np.linalg.norm(np.diff(t, axis=0), axis=1)
    if step.size and step.max() > MAX_STEP_M:
        k = int(np.argmax(step))
        raise InputError(f"pose {k} -> {k + 1}: the camera jumps {step[k]:.4g} m in one frame "
                         f"(at most {MAX_STEP_M:g} m can be rendered)", path)
    if step.sum() > MAX_PATH_M:
        raise InputError(f"the path is {step.sum() / 1000:.4g} km long; at most {MAX_PATH_M / 1000:g} km can be "
                         "rendered (use --frames to take its start)", path)


def run(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from ..fileio import check_out_dir
    from ..layout import check_name
    from ..synth import generate
    from ..synth.generate import SCALE_RANGE, load_trajectory, plan
    from ..synth.presets import check_crossings_per_km, check_texture

    if args.frames is None and args.trajectory is None:
        raise InputError("--frames is required without --trajectory")
    if args.frames is not None and not 2 <= args.frames <= MAX_FRAMES:
        raise InputError(f"--frames must lie in 2-{MAX_FRAMES}, got {args.frames}")
    if not SCALE_RANGE[0] <= args.scale <= SCALE_RANGE[1]:
        raise InputError(f"--scale must be in [{SCALE_RANGE[0]:g}, {SCALE_RANGE[1]:g}], got {args.scale}")
    if args.sequences is not None and args.sequences < 1:
        raise InputError(f"--sequences must be at least 1, got {args.sequences}")
    if not 0.0 <= args.traffic_scale <= 10.0:
        raise InputError(f"--traffic-scale must be in [0, 10], got {args.traffic_scale}")
    check_crossings_per_km(args.crossings_per_km, "--crossings-per-km")
    check_texture(args.texture, "--texture")
    if args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    device = check_device(args.device)
    out = check_out_dir(args.out)
    # --help promises one sequence by default; with a trajectory folder: one per file
    sequences = 1 if args.sequences is None and args.trajectory is None else args.sequences
    if args.trajectory is not None:
        for name, traj in plan(sequences, args.trajectory):
            check_name(name, "sequence name (the trajectory file's name)", traj)
            check_drivable(load_trajectory(traj, args.frames), traj)
    names = generate(
        args.preset, sequences, args.frames, args.scale, args.seed, out, args.trajectory,
        show_progress=not args.quiet, workers=args.workers, device=device, sensor=not args.no_sensor,
        exact=args.exact, audio=not args.no_audio, time_of_day=args.time_of_day, weather=args.weather,
        traffic_scale=args.traffic_scale, crossings_per_km=args.crossings_per_km, texture=args.texture,
        street=args.street,
    )
    print(f"{len(names)} sequence(s) in {args.out}: {', '.join(names)}")
    return 0
