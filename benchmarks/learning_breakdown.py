"""Where does a learning-benchmark model's error come from? Per held-out drive and per speed.

    .venv/bin/python benchmarks/learning_breakdown.py out/bench-learning/runs/xvo-b16-600-zen3-split
    .venv/bin/python benchmarks/learning_breakdown.py RUN [RUN ...] --train-sample 12

For each trained run (a folder of ``benchmarks/learning.py`` with ``model.safetensors``): per
held-out drive, the per-pair translation, step-length and yaw errors with the drive's true and
predicted step length (mean +- std, the mean bias, and their correlation); then the translation
error and bias of all held-out pairs binned by their true step length (stops, slow, cruising,
fast); and the same over a fixed random sample of training drives (how much is generalisation).
Written to ``<run>/breakdown.json`` and printed. Needs the benchmark's rendered data.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
BINS = ((0.0, 0.1), (0.1, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 10.0))  # true step length (m)


def drive_figures(pred_rel: np.ndarray, gt_rel: np.ndarray) -> dict:
    """Pair errors of one drive plus its true / predicted step length, bias and correlation."""
    from xvo.train.learning import pair_errors

    lp, lg = (np.linalg.norm(x[:, :3, 3], axis=1) for x in (pred_rel, gt_rel))
    corr = float(np.corrcoef(lp, lg)[0, 1]) if lg.std() > 1e-9 and lp.std() > 1e-9 else None
    return {**pair_errors(pred_rel, gt_rel), "gt_step": float(lg.mean()), "gt_step_std": float(lg.std()),
            "pred_step": float(lp.mean()), "pred_step_std": float(lp.std()), "bias": float((lp - lg).mean()),
            "corr": corr}


def speed_bins(pred_rel: np.ndarray, gt_rel: np.ndarray) -> list[dict]:
    """Translation error and step-length bias of the pairs in each true-step-length bin."""
    lp, lg = (np.linalg.norm(x[:, :3, 3], axis=1) for x in (pred_rel, gt_rel))
    err = np.linalg.norm(pred_rel[:, :3, 3] - gt_rel[:, :3, 3], axis=1)
    out = []
    for lo, hi in BINS:
        s = (lg >= lo) & (lg < hi)
        if s.any():
            out.append({"from_m": lo, "to_m": hi, "pairs": int(s.sum()), "trans_err": float(err[s].mean()),
                        "bias": float((lp - lg)[s].mean())})
    return out


def breakdown(run: Path, data: Path, train_sample: int) -> dict:
    from xvo.geometry import relative_poses
    from xvo.infer import predict_sequence
    from xvo.layout import list_sequences, read_sequence
    from xvo.model import XVO

    model = XVO.from_pretrained(run / "model.safetensors").eval()

    def predict(root: Path, names: list[str]) -> tuple[dict, np.ndarray, np.ndarray]:
        per, P, G = {}, [], []
        for n in names:
            g = relative_poses(read_sequence(root, n).poses)
            p = predict_sequence(model, root, n, batch_size=32).relative
            per[n] = drive_figures(p, g)
            P.append(p)
            G.append(g)
        return per, np.concatenate(P), np.concatenate(G)

    held, P, G = predict(data / "held-out", list_sequences(data / "held-out"))
    res = {"run": str(run), "held_out": held, "held_out_all": drive_figures(P, G), "held_out_bins": speed_bins(P, G)}
    names = list_sequences(data / "train")
    if train_sample:
        sample = sorted(np.random.default_rng(0).choice(names, min(train_sample, len(names)), replace=False).tolist())
        train, TP, TG = predict(data / "train", sample)
        res.update(train_sample=train, train_all=drive_figures(TP, TG), train_bins=speed_bins(TP, TG))
    return res


def print_breakdown(res: dict) -> None:
    print(f"== {res['run']}")
    for part in [p for p in ("held_out", "train_sample") if p in res]:
        for name, f in res[part].items():
            corr = "-" if f["corr"] is None else f"{f['corr']:.2f}"
            print(f"  {name:12s} trans {f['trans_err']:.3f} m  step {100 * f['step_err']:5.1f} %  yaw {f['yaw_err']:.3f} deg"
                  f"  true step {f['gt_step']:.2f} +- {f['gt_step_std']:.2f}  predicted {f['pred_step']:.2f} +- "
                  f"{f['pred_step_std']:.2f}  bias {f['bias']:+.3f}  corr {corr}")
        tag = "held_out_all" if part == "held_out" else "train_all"
        a = res[tag]
        print(f"  {'ALL ' + part:12s} trans {a['trans_err']:.3f} m  step {100 * a['step_err']:5.1f} %  yaw {a['yaw_err']:.3f} deg")
        for b in res["held_out_bins" if part == "held_out" else "train_bins"]:
            print(f"    true step [{b['from_m']:.1f}, {b['to_m']:.1f}) m: {b['pairs']:4d} pairs, trans {b['trans_err']:.3f} m,"
                  f" bias {b['bias']:+.3f} m")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders of benchmarks/learning.py")
    ap.add_argument("--data", type=Path, default=REPO / "out" / "bench-learning" / "data")
    ap.add_argument("--train-sample", type=int, default=12, help="training drives to predict (default 12; 0: none)")
    args = ap.parse_args(argv)
    if args.train_sample < 0:
        ap.error("--train-sample must be >= 0")
    for d in (args.data / "held-out", args.data / "train"):
        if not d.is_dir():
            print(f"error: {d} is missing: render the benchmark's data first (benchmarks/learning.py --render-only)",
                  file=sys.stderr)
            return 2
    for run in args.runs:
        if not (run / "model.safetensors").is_file():
            print(f"error: {run / 'model.safetensors'} is missing: not a finished benchmark run", file=sys.stderr)
            return 2
    import torch

    torch.set_num_threads(1)
    from xvo.train.learning import write_json

    for run in args.runs:
        res = breakdown(run, args.data, args.train_sample)
        write_json(run / "breakdown.json", res)
        print_breakdown(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
