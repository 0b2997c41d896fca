"""Does an uncertainty mean something? How well a model's per-pair uncertainties rank its errors.

    .venv/bin/python benchmarks/uncertainty.py                     # the shipped model
    .venv/bin/python benchmarks/uncertainty.py --model runs/a/model.safetensors --out out/bench-unc

The XVO filter keeps pseudo-labels whose matrix-Fisher entropy is below tau_u; that is worth doing
only where low entropy means low error. Per test set, from :func:`xvo.eval.pairs.entropy_ranking`:
Spearman's rho of the entropy with the per-pair translation error and with the rotation error
(the target is >= 0.3), the mean error of the lower-entropy half over the higher half's (what a
filter at the median keeps: <= 0.8 is the target), and a reliability plot: the median error per
entropy decile (it should rise). For a model with a translation sigma (``head.translation_sigma``)
the same figures of sigma against the translation error (key ``sigma``), and for every model
those of the forward-backward disagreement: metres between each pair's translation and that of
the inverted prediction of the pair played backwards (key ``reversal``; the labeller's
``consistency-fraction`` rule). Test sets: the learning benchmark's held-out synthetic drives
(``out/bench-learning/data/held-out``, where rendered) and real KITTI 07 frames 0-159 with its
60 % crop (../shared/data). Writes results.json, results.md and reliability.png to --out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))
HELD_OUT = REPO / "out" / "bench-learning" / "data" / "held-out"


def test_sets() -> tuple[dict[str, list[tuple[list[np.ndarray], np.ndarray]]], dict[str, str]]:
    """name -> [(frames, ground-truth poses), ...] of every test set that is here; skipped -> why."""
    import real

    from xvo.infer import read_frames, sequence_frames
    from xvo.layout import list_sequences, read_sequence
    from xvo.model.frames import centre_crop

    sets, skipped = {}, {}
    if HELD_OUT.is_dir():
        sets["held-out synthetic"] = [(list(read_frames(sequence_frames(HELD_OUT, s)[0])), read_sequence(HELD_OUT, s).poses)
                                      for s in list_sequences(HELD_OUT)]
    else:
        skipped["held-out synthetic"] = f"{HELD_OUT} is missing (benchmarks/learning.py renders it)"
    if real.KITTI07.is_dir():
        frames, gt, K = real.kitti07()
        sets["real KITTI 07"] = [(frames, gt)]
        sets["real KITTI 07, 60 % crop"] = [(centre_crop(frames, real.CROP)[0], gt)]
    else:
        skipped["real KITTI 07"] = f"{real.KITTI07} is missing"
    return sets, skipped


def unit_of(key: str) -> str:
    return "m" if key == "trans" else "deg"


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sigma = any("sigma" in r for r in results["sets"].values())
    fig, axes = plt.subplots(1, 4 if sigma else 3, figsize=(20 if sigma else 15, 3.6))
    for name, r in results["sets"].items():
        panels = [(axes[0], r, "trans", "entropy"), (axes[1], r, "rot", "entropy"),
                  (axes[2], r["reversal"], "trans", "forward-backward disagreement")]
        if "sigma" in r:
            panels.append((axes[3], r["sigma"], "trans", "translation sigma"))
        for ax, ranking, key, by in panels:
            v = ranking[f"{key}_median_by_bin"]
            ax.plot(np.arange(1, len(v) + 1), v, marker="o",
                    label=f"{name} (rho {ranking[f'spearman_{key}'] or 0:+.2f})")
            ax.set_xlabel(f"{by} decile (1 = most confident)")
            ax.set_ylabel(f"median {'translation' if key == 'trans' else 'rotation'} error ({unit_of(key)})")
    for ax in axes:
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(f"Reliability: {results['model']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(results: dict) -> str:
    lines = [f"Model: {results['model']}; {results['cpu']}; {results['date']}.", "",
             "| test set | pairs | Spearman(H, trans err) | Spearman(H, rot err) | kept / dropped half, trans | "
             "kept / dropped half, rot | Spearman(reversal, trans err) | kept / dropped by reversal, trans | "
             "Spearman(sigma, trans err) | kept / dropped half by sigma, trans |",
             "|---|---|---|---|---|---|---|---|---|---|"]

    def f(v):
        return "-" if v is None else f"{v:.2f}"

    for name, r in results["sets"].items():
        s, v = r.get("sigma", {}), r["reversal"]
        lines.append(f"| {name} | {r['pairs']} | {f(r['spearman_trans'])} | {f(r['spearman_rot'])} | "
                     f"{f(r['trans_kept_over_dropped'])} | {f(r['rot_kept_over_dropped'])} | "
                     f"{f(v['spearman_trans'])} | {f(v['trans_kept_over_dropped'])} | "
                     f"{f(s.get('spearman_trans'))} | {f(s.get('trans_kept_over_dropped'))} |")
    lines += [f"- {k}: skipped, {v}" for k, v in results["skipped"].items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from xvo.eval.pairs import entropy_ranking, per_pair_errors
    from xvo.fileio import write_json_atomic
    from xvo.geometry import relative_poses
    from xvo.infer import predict_frames, reversed_pair_disagreement
    from xvo.model import load_model
    from xvo.model.runtime import cpu_description

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", help="a checkpoint (default: the shipped model)")
    p.add_argument("--out", default="out/bench-uncertainty")
    p.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=None,
                   help="average each pair with its mirror or not (default: the model's test_time_mirror, as xvo run)")
    args = p.parse_args(argv)
    model = load_model(args.model).eval()
    sets, skipped = test_sets()
    mirror = model.config.test_time_mirror if args.mirror is None else args.mirror
    results = {"model": args.model or "the shipped default model", "cpu": cpu_description(), "mirror": mirror,
               "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "sets": {}, "skipped": skipped}
    for name, items in sets.items():
        h, sigma, fb, te, re_ = [], [], [], [], []
        for frames, gt in items:
            pred = predict_frames(model, frames, batch_size=16, mirror=mirror)
            t, r = per_pair_errors(pred.relative, relative_poses(gt[: len(frames)]))
            h.append(pred.entropy)
            fb.append(reversed_pair_disagreement(model, frames, pred.relative, batch_size=16, mirror=mirror))
            if pred.translation_sigma is not None:
                sigma.append(pred.translation_sigma)
            te.append(t)
            re_.append(r)
        te, re_ = np.concatenate(te), np.concatenate(re_)
        results["sets"][name] = entropy_ranking(np.concatenate(h), te, re_)
        results["sets"][name]["reversal"] = entropy_ranking(np.concatenate(fb), te, re_)
        if sigma:
            results["sets"][name]["sigma"] = entropy_ranking(np.concatenate(sigma), te, re_)
        print(json.dumps({"set": name, **{k: v for k, v in results["sets"][name].items()
                                          if not isinstance(v, list | dict)}}), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "results.json", results)
    (out / "results.md").write_text(markdown(results))
    plot(results, out / "reliability.png")
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
