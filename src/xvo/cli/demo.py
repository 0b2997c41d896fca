"""``xvo demo``: the whole pipeline in minutes on a CPU, with no data and no weights.

1. renders a small synthetic driving dataset (KITTI-like camera, exact poses),
2. trains the ``small`` teacher on some sequences,
3. predicts the trajectory of a held-out sequence with per-frame uncertainty,
4. evaluates it against the ground truth and plots both.

Every step is resumable: rerunning the command reuses what is already there.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="synthesise data, train a small teacher, predict and evaluate (no data needed)",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--train-sequences", type=int, default=3, help="synthetic training sequences (default 3)")
    p.add_argument("--frames", type=int, default=80, help="frames per sequence (default 80)")
    p.add_argument("--scale", type=float, default=0.2, help="resolution scale of the kitti preset (default 0.2)")
    p.add_argument("--steps", type=int, default=300, help="training steps (default 300)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..errors import InputError
    from ..eval import evaluate_detailed
    from ..eval.plots import plot_evaluation
    from ..eval.report import format_table, write_metrics
    from ..infer import predict_sequence, write_prediction
    from ..layout import read_sequence
    from ..model import XVO
    from ..synth.generate import generate_sequence
    from ..train.config import OptimConfig, SplitConfig, TrainConfig
    from ..train.trainer import resolve_device, train

    if args.train_sequences < 1 or args.frames < 10 or args.steps < 1:
        raise InputError("demo needs --train-sequences >= 1, --frames >= 10 and --steps >= 1")
    out = Path(args.out)
    data = out / "data"
    names = [f"{i:02d}" for i in range(args.train_sequences + 1)]
    print(f"[1/4] synthesising {len(names)} sequences of {args.frames} frames into {data}")
    for k, name in enumerate(names):
        generate_sequence("kitti", args.frames, scale=args.scale, seed=args.seed * 1000 + k, out_root=data,
                          seq_name=name, threads=None)
    train_seqs, test_seq = names[:-1], names[-1]

    print(f"[2/4] training the small teacher for {args.steps} steps on sequences {', '.join(train_seqs)}")
    cfg = TrainConfig(name="demo-teacher", out=str(out / "teacher"), model="small",
                      data=[SplitConfig(root=str(data), seqs=train_seqs)],
                      optim=OptimConfig(name="adamw", lr=3e-4, lr_decay=1.0, grad_clip=5.0),
                      epochs=10_000, max_steps=args.steps, batch_size=args.batch, workers=1,
                      seed=args.seed, device=args.device, log_every=20, ckpt_every=100)
    trained = train(cfg)
    print(f"      loss {trained.first_loss:.4f} -> {trained.last_loss:.4f}; model {trained.model_path}")

    print(f"[3/4] predicting held-out sequence {test_seq}")
    model = XVO.from_pretrained(trained.model_path).to(resolve_device(args.device)).eval()
    pred = predict_sequence(model, data, test_seq, progress=True)
    gt = read_sequence(data, test_seq).poses
    paths = write_prediction(pred, out / "prediction", name=test_seq, gt=gt)

    print("[4/4] evaluating against the ground truth (no alignment: metric scale)")
    result = evaluate_detailed({test_seq: gt}, {test_seq: pred.poses}, align="none", protocol="xvo")
    write_metrics(out / "eval", result.metrics)
    plot_evaluation(out / "eval", result)
    print(format_table(result.metrics))
    print(f"trajectory {paths['kitti']}, uncertainty {paths['uncertainty']}, plots {paths['plot']} and {out / 'eval'}")
    return 0
