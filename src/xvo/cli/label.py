"""``xvo label``: pseudo-label unlabelled sequences with a teacher and filter by confidence."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ..constants import TAU_U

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
    g.add_argument("--tau", type=float, default=None, help=f"keep pairs with entropy below this (default {TAU_U} nats)")
    g.add_argument("--keep", type=float, default=None, metavar="Q", help="keep the most confident fraction Q instead")
    p.add_argument("--batch", type=int, default=8, help="frame pairs per forward pass (default 8)")
    p.add_argument("--device", default="auto", help="auto (default: a GPU when there is one), cpu, cuda or cuda:N")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import math

    from ..device import resolve_device
    from ..errors import InputError
    from ..model.checkpoint import checkpoint_paths
    from ..train.label import pseudo_label, teacher_fingerprint
    from ._model import load_model_checked

    if args.batch < 1:
        raise InputError(f"--batch must be at least 1, got {args.batch}")
    if args.tau is not None and not math.isfinite(args.tau):
        raise InputError(f"--tau must be a finite number of nats, got {args.tau}")
    if args.keep is not None and not 0.0 < args.keep <= 1.0:
        raise InputError(f"--keep must lie in (0, 1], got {args.keep}")
    device = resolve_device(args.device)
    model = load_model_checked(args.model, device)
    weights, _ = checkpoint_paths(args.model)
    rule = "fraction" if args.keep is not None else "entropy"
    s = pseudo_label(model, args.data, seqs=args.seqs, rule=rule, tau=args.tau,
                     fraction=args.keep if args.keep is not None else 0.3, batch_size=args.batch,
                     progress=not args.quiet, teacher_id=teacher_fingerprint(weights), teacher_source=str(weights))
    print(f"labelled {s.pairs} pairs in {s.sequences} sequences; kept {s.kept} ({100 * s.kept_fraction:.1f} %) "
          f"with entropy {'<' if rule == 'entropy' else '<='} {s.threshold:.4f}")
    return 0
