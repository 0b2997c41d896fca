"""``xvo label``: pseudo-label unlabelled sequences: the teacher's pose labels (``--model``,
filtered by confidence) and the auxiliary labels of pretrained models (``--aux seg,flow,depth``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._options import add_precision_argument

RANKED_RULES = {"entropy": "fraction", "sigma": "sigma-fraction", "consistency": "consistency-fraction"}
"""``--keep Q --rank-by WHAT``: the labeller's rule (xvo.train.label.pose.RULES)."""


def register(sub: argparse._SubParsersAction) -> None:
    from ..constants import TAU_U

    p = sub.add_parser(
        "label",
        help="pseudo-label unlabelled video: teacher poses (--model) and auxiliary labels (--aux)",
        description="With --model, run the teacher on every frame pair of DATA (a dataset root in the common "
        "layout, e.g. from `xvo ingest`) and write DATA/pseudo/<seq>/labels.npz with the kept pairs. With --aux, "
        "label every frame with pretrained models and write the layout's mask/, flow/ and depth/ folders at "
        "the student decoder's size (resumable; see docs/training.md, 'Auxiliary pseudo-labels').",
    )
    p.add_argument("--model", help="teacher checkpoint (.safetensors): pose pseudo-labels (default without --aux: "
                   "the model the package ships)")
    p.add_argument("--data", required=True, help="dataset root to label")
    p.add_argument("--seqs", nargs="*", help="sequences (default: all)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--tau", type=float, default=None, help=f"keep pairs with entropy below this (default {TAU_U} nats)")
    g.add_argument("--keep", type=float, default=None, metavar="Q", help="keep the most confident fraction Q instead")
    p.add_argument("--rank-by", choices=("entropy", "sigma", "consistency"), default="entropy",
                   help="with --keep: rank the pairs by the rotation entropy (default), by the translation sigma "
                        "(a teacher with head.translation_sigma) or by how well each pair's prediction agrees with "
                        "the inverse of the pair played backwards (twice the cost)")
    p.add_argument("--per-sequence", action="store_true",
                   help="with --keep: keep the fraction Q of each sequence instead of the whole pool's (a "
                        "score in metres is smallest on slow drives: a pool-wide cut keeps whole slow videos)")
    p.add_argument("--batch", type=int, default=8, help="frame pairs per forward pass (default 8)")
    p.add_argument("--device", default="auto", help="auto (default: a GPU when there is one), cpu, cuda or cuda:N")
    add_precision_argument(p)
    a = p.add_argument_group("auxiliary labels")
    a.add_argument("--aux", metavar="TASKS", help="comma-separated subset of seg, flow, depth")
    a.add_argument("--flow", default="dis", metavar="NAME",
                   help="flow labeller: dis (OpenCV, no weights; default), raft or raft-small (torchvision)")
    a.add_argument("--seg-weights", metavar="FILE", help="Mask R-CNN weights (default: torchvision's cache)")
    a.add_argument("--flow-weights", metavar="FILE", help="RAFT weights (default: torchvision's cache)")
    a.add_argument("--depth-weights", metavar="FILE", help="GLPDepth NYU weights (best_model_nyu.ckpt or .safetensors)")
    a.add_argument("--download", action="store_true",
                   help="download torchvision's weights into its cache when absent (never done otherwise)")
    a.add_argument("--label-size", metavar="HxW",
                   help="size of the written labels, or 'full' (default: the decoder output of --preset)")
    a.add_argument("--preset", default="paper", help="model preset or .yaml whose decoder size the labels take (default paper)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..device import resolve_device
    from ..errors import InputError

    if args.model is None and args.aux is None:  # pose labels of the shipped default model
        from ..model.default import default_model_path

        args.model = str(default_model_path(check=True))
        print(f"teacher: the shipped default model ({Path(args.model).name}; docs/model-card.md)")
    if args.batch < 1:
        raise InputError(f"--batch must be at least 1, got {args.batch}")
    tasks = _aux_tasks(args.aux) if args.aux is not None else []
    device = resolve_device(args.device)
    # The aux labellers (and their weight files) are found before the pose pass, so a missing
    # weight file fails in seconds, not after the teacher has labelled the whole folder.
    labellers = _aux_labellers(args, tasks, device) if tasks else None
    if args.model is not None:
        _pose(args, device)
    if labellers:
        _aux(args, labellers)
    return 0


def _aux_tasks(text: str) -> list[str]:
    from ..errors import InputError
    from ..train.label.dense import ORDER

    tasks = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in tasks if t not in ORDER]
    if bad or not tasks:
        raise InputError(f"--aux {text!r}: expected a comma-separated subset of {', '.join(ORDER)}")
    return tasks


def _aux_labellers(args: argparse.Namespace, tasks: list[str], device) -> dict:
    from ..errors import InputError
    from ..train.label.labellers import make_labeller

    given = {"seg": args.seg_weights, "flow": args.flow_weights, "depth": args.depth_weights}
    stray = [t for t, w in given.items() if w is not None and t not in tasks]
    if stray:
        raise InputError(f"--{stray[0]}-weights given but {stray[0]} is not in --aux {args.aux}")
    return {t: make_labeller(t, args.flow if t == "flow" else None, given[t], device, args.download) for t in tasks}


def _aux(args: argparse.Namespace, labellers: dict) -> None:
    from ..errors import InputError
    from ..model import model_config
    from ..train.label.dense import label_aux, parse_size

    if args.label_size is not None:
        size = parse_size(args.label_size)
    else:
        try:
            size = tuple(model_config(args.preset).dense_out_size)
        except InputError as e:
            raise InputError(f"--preset: {e}") from None
    tasks = list(labellers)
    s = label_aux(args.data, labellers, seqs=args.seqs, label_size=size, batch_size=args.batch,
                  progress=not args.quiet)
    where = "full size" if size is None else f"{size[0]}x{size[1]}"
    for t in tasks:
        rec = labellers[t].record()
        sha = (rec["weights_sha256"] or "")[:19]
        print(f"{t}: {rec['labeller']}{' ' + sha if sha else ''}: wrote {s.written.get(t, 0)} files, "
              f"kept {s.reused.get(t, 0)} from before ({where})")
    for seq, t in s.foreign:
        print(f"{t}: sequence {seq} already has labels from another producer; kept")


def _pose(args: argparse.Namespace, device) -> None:
    import math

    from ..errors import InputError
    from ..model import load_model
    from ..model.checkpoint import checkpoint_paths
    from ..train.label import pseudo_label, teacher_fingerprint

    if args.tau is not None and not math.isfinite(args.tau):
        raise InputError(f"--tau must be a finite number of nats, got {args.tau}")
    if args.keep is not None and not 0.0 < args.keep <= 1.0:
        raise InputError(f"--keep must lie in (0, 1], got {args.keep}")
    if args.rank_by != "entropy" and args.keep is None:
        raise InputError(f"--rank-by {args.rank_by} ranks the pairs for --keep Q; give --keep")
    if args.per_sequence and args.keep is None:
        raise InputError("--per-sequence keeps a fraction of each sequence; give --keep Q")
    model = load_model(args.model, map_location=device)
    weights, _ = checkpoint_paths(args.model)
    rule = "entropy" if args.keep is None else RANKED_RULES[args.rank_by]
    s = pseudo_label(model, args.data, seqs=args.seqs, rule=rule, tau=args.tau,
                     fraction=args.keep if args.keep is not None else 0.3, batch_size=args.batch,
                     precision=args.precision, progress=not args.quiet, teacher_id=teacher_fingerprint(weights), teacher_source=str(weights),
                     per_sequence=args.per_sequence)
    print(f"labelled {s.pairs} pairs in {s.sequences} sequences; kept {s.kept} ({100 * s.kept_fraction:.1f} %) "
          + (f"with entropy {'<' if rule == 'entropy' else '<='} {s.threshold:.4f}" if args.rank_by == "entropy"
             else f"with {'translation sigma' if args.rank_by == 'sigma' else 'reversal disagreement'} "
                  f"<= {s.threshold:.4f} m"))
