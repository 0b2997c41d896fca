"""Held-out error of fine-tunes and of their weight averages (model soups), run by run.

    .venv/bin/python benchmarks/learning_soups.py --out docs/images/soups.png \\
        --group "7200 s run" xvo-no-crop-wd-still-aux10-7200-x4-zen3 \\
        --group "fine-tunes of it" RUN RUN SOUP ...

Reads ``out/bench-learning/rows/<row>.json`` (written by ``benchmarks/learning.py``, soups by its
``--average``) and draws one column per group: each run's pooled held-out step-length error
(filled, left half: plain; hollow, right half: with ``--mirror``), soups as stars, with the issue's 10 % target and the
constant-motion baseline's figure in the title. Prints the same figures as a table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", default=str(REPO / "out" / "bench-learning" / "rows"))
    ap.add_argument("--group", nargs="+", action="append", required=True, metavar=("LABEL", "ROW"))
    ap.add_argument("--key", default="step_err", choices=("step_err", "trans_err", "yaw_err"))
    ap.add_argument("--out", required=True, metavar="PNG")
    args = ap.parse_args(argv)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    scale, unit = (100.0, "%") if args.key == "step_err" else (1.0, "m" if args.key == "trans_err" else "deg")
    fig = Figure(figsize=(1.6 + 1.5 * len(args.group), 4.0))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    const = None
    for x, (label, *rows) in enumerate(args.group):
        if not rows:
            raise SystemExit(f"error: --group {label!r} names no row")
        for k, row in enumerate(rows):
            f = Path(args.rows) / f"{row}.json"
            if not f.is_file():
                raise SystemExit(f"error: {f} not found (train or average that row first)")
            rec = json.loads(f.read_text())
            plain = scale * rec["eval"]["held-out"]["model"][args.key]
            mirror = scale * rec["eval_mirror"]["held-out"]["model"][args.key] if rec.get("eval_mirror") else None
            const = scale * rec["eval"]["held-out"]["constant"][args.key]
            soup = "averaged_from" in rec
            dx = -0.3 + 0.25 * k / max(len(rows) - 1, 1)  # plain on the left half, mirror on the right
            style = {"marker": "*", "s": 160, "color": "C3"} if soup else {"marker": "o", "s": 40, "color": "C0"}
            ax.scatter([x + dx], [plain], zorder=3, **style)
            if mirror is not None:
                ax.scatter([x + dx + 0.35], [mirror], zorder=3, facecolors="none", edgecolors=style["color"],
                           marker=style["marker"], s=style["s"])
            print(f"{label:28s} {row:60s} {'soup' if soup else 'run ':4s} steps {rec['steps']:>6}  "
                  f"{args.key} {plain:.3f}{unit}" + (f"  mirror {mirror:.3f}{unit}" if mirror is not None else ""))
    if args.key == "step_err":
        ax.axhline(10.0, color="k", ls="--", lw=1, label="target 10 %")
    ax.scatter([], [], marker="o", color="C0", label="run")
    ax.scatter([], [], marker="*", s=160, color="C3", label="weight average (soup)")
    ax.scatter([], [], marker="o", facecolors="none", edgecolors="C0", label="hollow (right): with --mirror")
    ax.set_xticks(range(len(args.group)), [g[0] for g in args.group], fontsize=8)
    ax.set_ylabel(f"held-out {args.key.replace('_err', '')} error ({unit})")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(f"Learning benchmark, held-out drives (constant motion: {const:.3g} {unit})", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
