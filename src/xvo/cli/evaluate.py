"""``xvo evaluate``: trajectory errors of predictions against ground truth (tables, json, csv, plots)."""

from __future__ import annotations

import argparse

EPILOG = """\
GT and each PRED are a directory of <seq>.txt (or <seq>.tum) files or a single trajectory
file (KITTI: 12 numbers a line; TUM: t tx ty tz qx qy qz qw). Poses are paired by timestamp
when both sides have timestamps (TUM files, or KITTI files with --gt-times / --pred-times),
at most --t-max-diff seconds apart after adding --t-offset to the prediction's; otherwise
by order. Without --seqs the prediction's sequences are evaluated.

Statistics: the table's ATE column is the RMSE and its RPE columns the means (--stat picks
another); every statistic (rmse mean median std min max sse, as evo) is printed below it
and written to metrics.json / metrics.csv.
Alignments: scale-origin = least-squares factor about the first frame (kitti-odom-eval
--align scale; 'scale' is its old name); scale-umeyama = the Umeyama similarity's scale
(evo -s); se3 = evo -a; sim3 = evo -as; step-scale = every step rescaled to the ground truth.
Units: t_rel %, r_rel deg/100 m, ate m, rpe_t m, rpe_r deg, scale error unitless.
Examples:
  xvo evaluate --gt poses/ --pred results/ --protocol devkit --out eval/ --plot
  xvo evaluate --gt gt.tum --pred a.tum b.tum --names A B --align se3 --delta 10 --delta-unit m
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    from ..eval.align import ALIGN_ALIASES, ALIGN_MODES  # NumPy only: keeps `xvo --help` fast
    from ..eval.associate import MAX_DIFF_S
    from ..eval.metrics import DELTA_UNITS, STAT_KEYS
    from ..eval.pipeline import PROTOCOLS

    p = subparsers.add_parser(
        "evaluate",
        help="evaluate predicted trajectories against ground truth (t_rel, r_rel, ATE, RPE, se)",
        description="Evaluate predicted trajectories against ground truth: KITTI t_rel / r_rel,\n"
        "ATE and RPE with evo's statistics, scale error, printed as tables; metrics.json / .csv /\n"
        ".md / .tex with --out; several methods at once with --pred A B C.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--gt", required=True, help="ground truth: directory of <seq>.txt or one file")
    p.add_argument("--pred", required=True, nargs="+", metavar="PRED",
                   help="prediction(s): directory of <seq>.txt or one file; several: one method each")
    p.add_argument("--names", nargs="+", metavar="NAME", help="method names, one per --pred (default: file or folder names)")
    p.add_argument("--seqs", nargs="+", metavar="SEQ", help="sequences to evaluate (default: the prediction's)")
    p.add_argument("--align", choices=(*ALIGN_MODES, *ALIGN_ALIASES), default="none",
                   help="alignment of the prediction (default: none); see below")
    p.add_argument(
        "--protocol", choices=PROTOCOLS, default="xvo",
        help="mean t_rel/r_rel over sequences (xvo, default) or pooled over all segments (devkit)",
    )
    p.add_argument("--format", choices=("kitti", "tum"), default=None, help="trajectory format (default: detect)")
    p.add_argument("--delta", type=float, default=1, help="RPE pair distance (default 1)")
    p.add_argument("--delta-unit", choices=DELTA_UNITS, default="frames", help="unit of --delta: frames or m (path length)")
    p.add_argument("--all-pairs", action="store_true", help="RPE over every pair at --delta, not consecutive ones")
    p.add_argument("--pairs-from", choices=("pred", "gt"), default="pred",
                   help="path length for --delta-unit m: the prediction's (evo's default) or the ground truth's")
    p.add_argument("--t-max-diff", type=float, default=MAX_DIFF_S, metavar="S",
                   help=f"largest timestamp difference of an associated pair (default {MAX_DIFF_S} s)")
    p.add_argument("--t-offset", type=float, default=0.0, metavar="S", help="added to the prediction's timestamps (s)")
    p.add_argument("--gt-times", metavar="PATH", help="times file (or folder of <seq>.txt / <seq>/times.txt) for KITTI ground truth")
    p.add_argument("--pred-times", metavar="PATH", help="times file (or folder) for KITTI predictions")
    p.add_argument("--stat", choices=STAT_KEYS, default=None,
                   help="statistic of the ATE and RPE table columns (default: ATE rmse, RPE mean)")
    p.add_argument("--out", metavar="DIR", help="write DIR/metrics.json, .csv, .md and .tex")
    p.add_argument("--plot", action="store_true", help="also write DIR/<seq>.<fmt> and DIR/summary.<fmt> (needs --out)")
    p.add_argument("--plot-format", choices=("png", "pdf", "svg"), default="png", help="figure format (default png)")
    p.add_argument("--up", choices=("x", "y", "z"), default="y",
                   help="the camera's up axis, left out of the top-down view (default y: KITTI camera)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import InputError, XvoError
    from ..eval import RPESettings, evaluate_methods
    from ..eval.report import format_stats, format_table, write_metrics

    if args.plot and not args.out:
        raise XvoError("--plot needs --out DIR to write the figures into")
    try:
        rpe = RPESettings(args.delta, args.delta_unit, args.all_pairs, args.pairs_from)
    except ValueError as e:
        raise InputError(str(e)) from None
    comparison = evaluate_methods(
        args.gt, args.pred, args.names, align=args.align, protocol=args.protocol, seqs=args.seqs,
        fmt=args.format or "auto", rpe=rpe, max_diff=args.t_max_diff, offset=args.t_offset,
        gt_times=args.gt_times, pred_times=args.pred_times,
    )
    several = len(comparison.methods) > 1
    metrics = comparison.metrics if several else next(iter(comparison.methods.values())).metrics
    print(format_table(metrics, args.stat), flush=True)
    print()
    print(format_stats(metrics), flush=True)
    for name, ev in comparison.methods.items():
        for seq, inp in ev.metrics["inputs"]["sequences"].items():
            if inp["matched"] != inp["pred_poses"] or inp["matched"] != inp["gt_poses"]:
                print(f"{name + ' ' if several else ''}{seq}: associated {inp['matched']} poses by "
                      f"{inp['associated_by']} (ground truth {inp['gt_poses']}, prediction {inp['pred_poses']})")
    if not args.out:
        return 0
    try:
        paths = write_metrics(args.out, metrics, args.stat)
        print("wrote " + ", ".join(str(p) for p in paths))
        if args.plot:
            from ..eval.plots import plot_comparison

            figures = plot_comparison(args.out, comparison, fmt=args.plot_format, up=args.up)
            print(f"wrote {len(figures)} figures into {args.out}")
    except OSError as e:  # unwritable --out: a user mistake, not a crash
        raise XvoError(f"cannot write into {args.out}: {e.strerror or e}") from None
    return 0
