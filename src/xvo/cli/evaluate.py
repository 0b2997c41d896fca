"""``xvo evaluate``: trajectory errors of predictions against ground truth (table, json, csv, plots)."""

from __future__ import annotations

import argparse

EPILOG = """\
GT and PRED are each a directory of <seq>.txt files or a single trajectory file
(KITTI: 12 numbers a line; TUM: t tx ty tz qx qy qz qw, associated by order).
Without --seqs the prediction's sequences are evaluated.
Units: t_rel %, r_rel deg/100 m, ate m, rpe_t m, rpe_r deg, scale error unitless.
Example:
  xvo evaluate --gt ../shared/data/trajectories/kitti --pred results/ --protocol devkit --out eval/ --plot
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    from ..eval.align import ALIGN_MODES  # NumPy only: keeps `xvo --help` fast
    from ..eval.pipeline import PROTOCOLS

    p = subparsers.add_parser(
        "evaluate",
        help="evaluate predicted trajectories against ground truth (t_rel, r_rel, ATE, RPE, se)",
        description="Evaluate predicted trajectories against ground truth: KITTI t_rel / r_rel,\n"
        "ATE, RPE and scale error, printed as a table; metrics.json / metrics.csv with --out.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--gt", required=True, help="ground truth: directory of <seq>.txt or one file")
    p.add_argument("--pred", required=True, help="prediction: directory of <seq>.txt or one file")
    p.add_argument("--seqs", nargs="+", metavar="SEQ", help="sequences to evaluate (default: the prediction's)")
    p.add_argument("--align", choices=ALIGN_MODES, default="none", help="alignment of the prediction (default: none)")
    p.add_argument(
        "--protocol", choices=PROTOCOLS, default="xvo",
        help="mean t_rel/r_rel over sequences (xvo, default) or pooled over all segments (devkit)",
    )
    p.add_argument("--format", choices=("kitti", "tum"), default=None, help="trajectory format (default: detect)")
    p.add_argument("--out", metavar="DIR", help="write DIR/metrics.json and DIR/metrics.csv")
    p.add_argument("--plot", action="store_true", help="also write DIR/<seq>.png and DIR/summary.png (needs --out)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import XvoError
    from ..eval import evaluate_detailed
    from ..eval.report import format_table, write_metrics

    if args.plot and not args.out:
        raise XvoError("--plot needs --out DIR to write the figures into")
    result = evaluate_detailed(
        args.gt, args.pred, align=args.align, protocol=args.protocol, seqs=args.seqs,
        fmt=args.format or "auto",
    )
    print(format_table(result.metrics), flush=True)
    if not args.out:
        return 0
    try:
        json_path, csv_path = write_metrics(args.out, result.metrics)
        print(f"wrote {json_path} and {csv_path}")
        if args.plot:
            from ..eval.plots import plot_evaluation

            figures = plot_evaluation(args.out, result)
            print(f"wrote {len(figures)} figures into {args.out}")
    except OSError as e:  # unwritable --out: a user mistake, not a crash
        raise XvoError(f"cannot write into {args.out}: {e.strerror or e}") from None
    return 0
