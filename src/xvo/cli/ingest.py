"""``xvo ingest VIDEO_OR_DIR... --out DIR``: unlabelled videos -> the common layout."""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "ingest",
        help="decode videos into frames, times.txt, audio.wav and meta.json",
        description="Decode videos (files or folders, searched recursively) into the common layout: "
        "frames subsampled by timestamp to --fps, resized to --max-side, a stereo 44.1 kHz audio.wav "
        "(none when the video has no audio track) and meta.json. Resumable: finished videos are "
        "skipped; a failed video leaves nothing behind.",
    )
    p.add_argument("inputs", nargs="+", metavar="VIDEO_OR_DIR", help="video files or folders of videos")
    p.add_argument("--out", required=True, help="dataset root to write (sequences/<name>/ per video)")
    p.add_argument("--fps", type=float, default=10.0, help="target frame rate (default 10)")
    p.add_argument("--max-side", type=int, default=640, help="longest image side in pixels; 0 keeps the source size (default 640)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    p.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality 1-100 (default 95)")
    p.add_argument("--no-audio", action="store_true", help="do not write audio.wav")
    p.add_argument("--overwrite", action="store_true", help="re-ingest videos that are already complete")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..data.ingest import IngestOptions, ingest_many
    from ..errors import InputError

    if args.fps <= 0:
        raise InputError(f"--fps must be positive, got {args.fps}")
    if not 1 <= args.jpeg_quality <= 100:
        raise InputError(f"--jpeg-quality must be in 1..100, got {args.jpeg_quality}")
    if args.max_side < 0:
        raise InputError(f"--max-side must be >= 0, got {args.max_side}")
    opts = IngestOptions(fps=args.fps, max_side=args.max_side or None, jpeg_quality=args.jpeg_quality,
                         audio=not args.no_audio)
    if args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    results = ingest_many(args.inputs, args.out, opts, workers=args.workers,
                          overwrite=args.overwrite, progress=not args.quiet)
    failed = [r for r in results if r.status == "failed"]
    done = sum(r.status == "done" for r in results)
    skipped = sum(r.status == "skipped" for r in results)
    for r in failed:
        print(f"xvo ingest: error: {r.error}", file=sys.stderr)
    for r in results:
        early = (r.meta or {}).get("ended_early_s", 0.0) if r.status == "done" else 0.0
        if early:
            print(f"xvo ingest: warning: {r.source}: the video ends {early:g} s before its declared duration "
                  f"(kept {r.frames} frames; the file may have been cut short)", file=sys.stderr)
        if r.status == "done" and (r.meta or {}).get("audio_silent"):
            print(f"{r.source}: its audio track is digitally silent (peak {r.meta['audio_peak']:g}); "
                  "training gives it no audio label")
    print(f"ingested {done}, skipped {skipped} (already complete), failed {len(failed)}; "
          f"{sum(r.frames for r in results if r.status != 'failed')} frames in {args.out}")
    return 2 if failed else 0
