"""``xvo model summary``: parameter counts per part and tensor shapes after each stage."""

from __future__ import annotations

import argparse

EPILOG = """\
Examples:
  xvo model summary --config paper
  xvo model summary --config small --aux audio,seg,flow,depth --json
  xvo model summary --config my_model.yaml --set transformer.depth=6
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("model", help="inspect the XVO network (parameter counts, shapes)",
                              description="Inspect the XVO network.")
    sub = p.add_subparsers(dest="model_command", metavar="SUBCOMMAND", required=True)
    s = sub.add_parser("summary", help="parameter counts per part and tensor shape after each stage",
                       description="Parameter counts per part and the tensor shape after each stage "
                       "(one forward pass at batch 1, no weights needed).",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--config", default="paper", help="preset (paper, small) or a model YAML file (default: paper)")
    s.add_argument("--aux", default="", help="comma-separated auxiliary tasks: audio,seg,flow,depth (default: none)")
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. transformer.depth=6 (repeatable)")
    s.add_argument("--json", action="store_true", help="print JSON instead of a table")
    s.set_defaults(func=run)


def parse_aux(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def run(args: argparse.Namespace) -> int:
    import json

    from ..model.config import model_config
    from ..model.summary import format_summary, model_summary

    cfg = model_config(args.config, aux=parse_aux(args.aux), overrides=args.overrides)
    s = model_summary(cfg)
    print(json.dumps(s, indent=2) if args.json else format_summary(s))
    return 0
