"""``xvo run``: a metric trajectory with per-frame uncertainty from a video or an image folder."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run a model on a video, an image folder or a dataset sequence",
        description="Predict the camera trajectory (metres, no calibration) of INPUT: a video file "
        "(decoded at --fps), a folder of PNG/JPEG frames, or a sequence folder of the common layout. "
        "Writes OUT/trajectory.txt (KITTI), .tum, _uncertainty.csv and a plot.",
    )
    p.add_argument("input", help="video file, image folder, or <root>/sequences/<seq>")
    p.add_argument("--model", required=True, help="checkpoint (.safetensors)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--fps", type=float, default=10.0, help="frame rate to decode a video at (default 10)")
    p.add_argument("--max-side", type=int, default=640, help="longest side of decoded video frames")
    p.add_argument("--gt", help="ground-truth trajectory (KITTI/TUM) to evaluate against")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--device", default="auto")
    p.add_argument("--no-plot", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from ..errors import InputError
    from ..infer import (
        image_folder_frames,
        predict_frames,
        read_frames,
        sequence_frames,
        write_prediction,
    )
    from ..model import XVO
    from ..train.trainer import resolve_device

    src = Path(args.input)
    out = Path(args.out)
    if not src.exists():
        raise InputError("no such file or folder", src)
    model = XVO.from_pretrained(args.model).to(resolve_device(args.device)).eval()
    times = None
    if src.is_dir() and (src / "image_2").is_dir():
        files, times = sequence_frames(src.parent.parent, src.name)
    elif src.is_dir():
        files = image_folder_frames(src)
    else:
        from ..data.ingest import IngestOptions, ingest_video

        res = ingest_video(src, out / "frames", seq="video", options=IngestOptions(fps=args.fps, max_side=args.max_side))
        files, times = sequence_frames(out / "frames", res.seq)
    pred = predict_frames(model, read_frames(files), batch_size=args.batch, progress=True, total=len(files), times=times)
    gt = None
    if args.gt:
        from ..trajectory import read_trajectory

        gt = read_trajectory(args.gt).poses
        if len(gt) != len(pred):
            raise InputError(f"ground truth has {len(gt)} poses for {len(pred)} frames", args.gt)
    paths = write_prediction(pred, out, gt=gt, plot=not args.no_plot)
    length = float(np.linalg.norm(pred.relative[:, :3, 3], axis=1).sum())
    print(f"{len(pred)} frames, path length {length:.1f} m, median rotation entropy {float(np.median(pred.entropy)):.3f} nats")
    for kind, p in paths.items():
        print(f"  {kind:12s} {p}")
    if gt is not None:
        from ..eval import evaluate
        from ..eval.report import format_table

        print(format_table(evaluate({"run": gt}, {"run": pred.poses})))
    return 0
