"""``xvo run``: a metric trajectory with per-frame uncertainty from a video, an image folder or dataset sequences."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._options import add_precision_argument

EPILOG = """\
Outputs in OUT, for each sequence NAME (the sequence name, the video's or folder's name, or --name):
  NAME.txt (KITTI), NAME.tum (TUM, with the frames' times), NAME_uncertainty.csv, NAME.png,
so that `xvo evaluate --gt POSES --pred OUT` finds NAME.txt. With --gt: metrics.json, .csv,
.md and .tex in OUT (alignment --align) and the evaluation figures in OUT/eval.
Times: a sequence's times.txt; a video decoded at --fps (default 10); an image folder: frame k at
k / --fps when given, else times.txt in or beside the folder, else 10 fps.
Examples:
  xvo run dashcam.mp4 --out runs/dashcam             (the shipped default model)
  xvo run data/sequences/07 --model m.safetensors --out runs/ --gt data/poses
  xvo run data --seqs 00 01 --model m.safetensors --out runs/ && xvo evaluate --gt data/poses --pred runs/
  xvo run frames/ --glob '*-color.png' --fps 10 --model m.safetensors --out runs/
"""


def register(sub: argparse._SubParsersAction) -> None:
    from ..eval.align import ALIGN_ALIASES, ALIGN_MODES

    p = sub.add_parser(
        "run",
        help="run a model on a video, an image folder, a dataset sequence or several",
        description="Predict the camera trajectory (metres, no calibration) of INPUT: a video file "
        "(decoded at --fps), a folder of PNG/JPEG frames, a sequence folder of the common layout "
        "(<root>/sequences/<seq>), or a dataset root with --seqs.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("input", help="video file, image folder, <root>/sequences/<seq>, or a dataset <root>")
    p.add_argument("--model", default=None,
                   help="checkpoint (.safetensors; default: the model the package ships, docs/model-card.md)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seqs", nargs="+", metavar="SEQ", help="sequences of a dataset root (default: all of them)")
    p.add_argument("--name", help="output name of a single input (default: its sequence, video or folder name)")
    p.add_argument("--fps", type=float, default=None,
                   help="frame rate: to decode a video at (default 10), or of an image folder (overrides its times.txt)")
    p.add_argument("--glob", metavar="PATTERN", help="image folder: only the files matching PATTERN (e.g. '*-color.png')")
    p.add_argument("--max-side", type=int, default=640, help="longest side of decoded video frames")
    p.add_argument("--gt", help="ground truth to evaluate against: a trajectory file (KITTI/TUM) or a folder of <seq>.txt")
    p.add_argument("--gt-times", metavar="PATH", help="times file for a KITTI --gt (associates by timestamp)")
    p.add_argument("--align", choices=(*ALIGN_MODES, *ALIGN_ALIASES), default="none",
                   help="alignment for the evaluation with --gt (default none; see xvo evaluate --help)")
    p.add_argument("--batch", type=int, default=8,
                   help="frame pairs per forward pass of an image folder or a sequence (default 8); a video "
                   "streams one frame at a time through xvo.stream.Odometry, with its latency reported")
    add_precision_argument(p)
    p.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=None,
                   help="also predict every pair mirrored left-right and average the two (twice the cost; for "
                   "models trained with flips). Default: the model's own setting (test_time_mirror; on for the "
                   "shipped model, whose real KITTI 07 error it lowers from 0.061 to 0.052 m a pair)")
    p.add_argument("--device", default="auto", help="auto (default: a GPU when there is one), cpu, cuda or cuda:N")
    p.add_argument("--no-plot", action="store_true", help="do not draw NAME.png (nor the evaluation figures)")
    p.add_argument("--plot-format", choices=("png", "pdf", "svg"), default="png",
                   help="file format of the figures (default png)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import time

    from ..errors import InputError
    from ..fileio import check_out_dir
    from ..infer import check_input, input_frames, read_frames, write_prediction
    from ..stream import prefetch

    out = check_out_dir(args.out)
    if args.batch < 1:
        raise InputError(f"--batch must be at least 1, got {args.batch}")
    if args.fps is not None and not (0 < args.fps <= 1000):  # NaN fails this too
        raise InputError(f"--fps must be a frame rate in (0, 1000], got {args.fps}")
    src = Path(args.input)
    check_input(src, args.seqs, args.glob, args.name)  # before the model loads: the cheaper mistakes first

    from ..device import resolve_device
    from ..model import load_model
    from ..model.runtime import resolve_precision

    if args.model is None:
        from ..model.default import default_model_path

        args.model = str(default_model_path(check=True))
        print(f"model: the shipped default ({Path(args.model).name}; docs/model-card.md)")
    model = load_model(args.model, map_location=resolve_device(args.device))  # a bad checkpoint fails first
    used = resolve_precision(args.precision, next(model.parameters()).device, model.config.input_size)
    print(f"precision: {used}" + (" (auto: native bf16 here)" if args.precision == "auto" and used == "bf16" else ""))
    jobs = input_frames(src, out, seqs=args.seqs, glob=args.glob, fps=args.fps, max_side=args.max_side, name=args.name)
    for job in jobs:
        if job.source:
            print(job.source)
    # a missing or broken --gt is found before the (long) prediction, not after it
    gt_poses = _read_gt(Path(args.gt), [job.name for job in jobs]) if args.gt else {}

    preds = {}
    for job in jobs:
        name, files, times = job.name, job.files, job.times
        t0 = time.perf_counter()
        # a video streams through the live odometry, one frame at a time
        pred, latency = _predict_checked(model, args, name, prefetch(read_frames(files)), len(files), times, job.video)
        wall = time.perf_counter() - t0 + job.decode_s
        rate = f"{len(pred) / wall:.2f} frames/s (decoding included)"
        if latency is not None:
            rate += (f"; latency per frame {1e3 * latency['mean_s']:.1f} ms mean, {1e3 * latency['max_s']:.1f} ms max "
                     f"over {latency['pairs']} pairs")
        print(f"{name}: {rate}")
        gt = gt_poses.get(name)
        paths = write_prediction(pred, out, name=name, gt=gt if gt is not None and len(gt) == len(pred) else None,
                                 plot=not args.no_plot, plot_format=args.plot_format)
        print(f"{name}: {_summary(pred)}")
        for kind, p in paths.items():
            print(f"  {kind:12s} {p}")
        preds[name] = pred
    if args.gt:
        _evaluate(args, out, preds)
    return 0


def _summary(pred) -> str:
    """One line: frames, distance, speed range (where the frames have times), mean entropy."""
    import numpy as np

    from ..eval.pairs import speed_figures

    distance = float(np.linalg.norm(pred.relative[:, :3, 3], axis=1).sum())
    speed = ""
    times = pred.times
    if times is not None and len(times) > 1 and bool(np.all(np.diff(times) > 0)):
        f = speed_figures(pred.relative, times)
        speed = (f", speed {f['p5']:.1f}-{f['p95']:.1f} m/s (5th-95th percentile; median {f['median']:.1f}, "
                 f"{3.6 * f['median']:.0f} km/h)")
    return (f"{len(pred)} frames, distance {distance:.1f} m{speed}, "
            f"mean rotation entropy {float(np.mean(pred.entropy)):.3f} nats")


def _predict_checked(model, args: argparse.Namespace, name: str, frames, n: int, times, live: bool = False):
    """predict_frames (``live``: predict_live, and its latency statistics), checked for non-finite
    outputs (:func:`xvo.infer.checked_prediction`). Returns (prediction, latency or None)."""
    from ..infer import checked_prediction, predict_frames, predict_live

    if live:
        return checked_prediction(lambda: predict_live(model, frames, times, progress=not args.quiet, total=n,
                                                       precision=args.precision, mirror=args.mirror), name, args.model)
    pred = checked_prediction(lambda: predict_frames(model, frames, batch_size=args.batch, progress=not args.quiet,
                                                     total=n, times=times, precision=args.precision,
                                                     mirror=args.mirror), name, args.model)
    return pred, None


def _read_gt(gt: Path, names: list[str]) -> dict:
    """name -> ground-truth poses of every output name, read (and so checked) up front: a file
    (one input) or a folder of NAME.txt / NAME.tum."""
    from ..errors import InputError
    from ..trajectory import read_trajectory

    if gt.is_file():
        if len(names) > 1:
            raise InputError(f"--gt is a single trajectory file but {len(names)} sequences are predicted; "
                             "give a folder of <seq>.txt", gt)
        return {names[0]: read_trajectory(gt).poses}
    if not gt.is_dir():
        raise InputError("--gt: no such file or folder", gt)
    poses = {}
    for name in names:
        path = next((p for p in (gt / f"{name}.txt", gt / f"{name}.tum") if p.is_file()), None)
        if path is None:
            raise InputError(f"--gt: no ground truth {name}.txt (or {name}.tum) for {name!r} in this folder", gt)
        poses[name] = read_trajectory(path).poses
    return poses


def _evaluate(args: argparse.Namespace, out: Path, preds: dict) -> None:
    from ..eval import evaluate_detailed
    from ..eval.plots import plot_evaluation
    from ..eval.report import format_table, write_metrics
    from ..trajectory import Trajectory

    result = evaluate_detailed(
        args.gt, {n: Trajectory(p.poses, p.times) for n, p in preds.items()}, align=args.align,
        seqs=list(preds), gt_times=args.gt_times, name=Path(args.model).stem,
    )
    print(format_table(result.metrics))
    paths = write_metrics(out, result.metrics)
    print("wrote " + ", ".join(str(p) for p in paths))
    if not args.no_plot:
        plot_evaluation(out / "eval", result, fmt=args.plot_format)

