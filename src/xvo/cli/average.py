"""``xvo average``: the uniform average of the weights of several checkpoints (a model soup)."""

from __future__ import annotations

import argparse

EPILOG = """\
Fine-tunes of one start (other seeds, other data, other lengths) sit in one basin of the loss:
the average of their weights is one model, as fast as each, and usually better than each
(docs/training.md, "Averaging checkpoints"). The same holds for the last checkpoints of one run
at a low learning rate (stochastic weight averaging). The checkpoints must have one model
configuration. Checkpoints of unrelated runs (other random starts) do not in general average into a working model.
Example:
  xvo average runs/ft-a runs/ft-b runs/ft-c --out runs/soup/model.safetensors
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("average", help="average the weights of checkpoints of one model (a model soup)",
                              description="Write the uniform average of the weights of two or more checkpoints "
                              "of one model configuration (fine-tunes of one start, or the last checkpoints of one "
                              "run).", epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("models", nargs="+", metavar="CKPT", help="checkpoints (.safetensors, its .json, or a run folder)")
    p.add_argument("--out", required=True, metavar="FILE", help="output checkpoint (.safetensors; its .json beside it)")
    p.add_argument("--force", action="store_true",
                   help="replace files at --out (or its .json) that are not an xvo checkpoint")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..errors import InputError
    from ..fileio import check_out_dir
    from ..model.checkpoint import average_checkpoints, checkpoint_paths

    out = Path(args.out)
    if out.is_dir():
        raise InputError("--out must be a checkpoint file name (e.g. soup.safetensors), but a folder is there", out)
    check_out_dir(checkpoint_paths(out)[0].parent, "--out's folder")
    weights = average_checkpoints(args.models, out, force=args.force)
    print(f"wrote {weights} (the average of {len(args.models)} checkpoints) and {weights.with_suffix('.json').name}")
    return 0
