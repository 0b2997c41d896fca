"""``xvo experiment``: reproducible experiments, each one command.

``xvo experiment recipe``: the XVO recipe measured (the paper's Table 4 in miniature):
render a labelled source domain, an unlabelled pool with audio and target domains; train a
teacher per seed; pseudo-label the pool (with and without the entropy filter, checked against
the pool's hidden poses); train the students (no filter, filter, + audio, seg, flow, depth,
all); evaluate every model on every target; write report.md, report.json and figures/.
Resumable at any step: rerun the same command to continue (docs/experiments.md).
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help="reproducible experiments (recipe: teacher -> pseudo-labels -> students)",
                       description=__doc__.split("\n\n")[0] if __doc__ else None)
    exp = p.add_subparsers(dest="experiment", metavar="EXPERIMENT")
    r = exp.add_parser("recipe", help="teacher -> filtered pseudo-labels -> students with auxiliary tasks, "
                                      "across camera domains, as one table",
                       description=__doc__.split("\n\n")[1] if __doc__ else None)
    r.add_argument("--out", required=True, help="experiment folder (a rerun resumes there)")
    r.add_argument("--grid", default="quick",
                   help="toy (CI, minutes), quick (this CPU, hours), real (the real dashcam videos as the pool, "
                        "this CPU, about an hour), paper (a GPU) or a grid YAML file (default quick)")
    r.add_argument("--seeds", type=int, default=None, help="training seeds (default: the grid's)")
    r.add_argument("--rows", nargs="+", default=None, metavar="ROW",
                   help="only these rows (the teacher always runs); default: every row of the grid")
    r.add_argument("--jobs", type=int, default=1, help="steps run at once, one process and torch thread each (default 1)")
    r.add_argument("--plan", action="store_true", help="print the steps and which are done, run nothing")
    r.add_argument("--quiet", action="store_true", help="no progress bars (the step lines still print)")
    r.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                   help="grid overrides, e.g. source.sequences=16 'train=[max_steps=100]' data_dir=/data")
    r.set_defaults(func=run_recipe)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_recipe(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from ..fileio import check_out_dir
    from ..train.recipe import Paths, plan, run_recipe
    from ..train.recipe_config import load_recipe_config

    if args.jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {args.jobs}")
    overrides = list(args.overrides)
    if args.seeds is not None:
        overrides.append(f"seeds={args.seeds}")
    cfg = load_recipe_config(args.grid, overrides)
    check_out_dir(args.out, "--out")
    if args.plan:
        paths = Paths(args.out)
        for s in plan(cfg, args.rows):
            state = "done" if paths.marker(s.name).is_file() else "todo"
            print(f"{state:4s}  {s.name}  <- {', '.join(s.deps) or '-'}")
        return 0
    summary = run_recipe(cfg, args.out, rows=args.rows, jobs=args.jobs, progress=not args.quiet)
    home = summary.get("home")
    if home and home["teacher"] is not None and home["constant"] is not None:
        print(f"teacher on its own domain ({home['domain']}): {home['metric']} {home['teacher']:.3f} vs constant "
              f"motion {home['constant']:.3f}: {'beats' if home['beats_constant'] else 'does NOT beat'} it")
    for e in summary.get("effects", []):
        print(f"{e['effect']:30s} {e['domain']:12s} {e['verdict']}")
    return 0
