"""``xvo label``: pseudo-label unlabelled sequences with a teacher and filter by confidence."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "label",
        help="pseudo-label unlabelled video with a teacher (entropy filter)",
        description="Run the teacher on every frame pair of DATA (a dataset root in the common layout, "
        "e.g. from `xvo ingest`) and write DATA/pseudo/<seq>/labels.npz with the kept pairs.",
    )
    p.add_argument("--model", required=True, help="teacher checkpoint (.safetensors)")
    p.add_argument("--data", required=True, help="dataset root to label")
    p.add_argument("--seqs", nargs="*", help="sequences (default: all)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--tau", type=float, default=None, help="keep pairs with entropy below this (default -5.668 nats)")
    g.add_argument("--keep", type=float, default=None, metavar="Q", help="keep the most confident fraction Q instead")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--device", default="auto")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..model import XVO
    from ..train.label import pseudo_label
    from ..train.trainer import resolve_device

    model = XVO.from_pretrained(args.model).to(resolve_device(args.device)).eval()
    rule = "fraction" if args.keep is not None else "entropy"
    s = pseudo_label(model, args.data, seqs=args.seqs, rule=rule, tau=args.tau,
                     fraction=args.keep if args.keep is not None else 0.3, batch_size=args.batch,
                     teacher_id=str(args.model))
    print(f"labelled {s.pairs} pairs in {s.sequences} sequences; kept {s.kept} ({100 * s.kept_fraction:.1f} %) "
          f"with entropy {'<' if rule == 'entropy' else '<='} {s.threshold:.4f}")
    return 0
