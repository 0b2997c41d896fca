"""Self-training on real video: students of the shipped model on the real dashcam pool.

    .venv/bin/python benchmarks/real_pool_students.py --out out/real-pool-students [--steps 400] [--seeds 0]

The teacher is the model the package ships (DIS flow + texture, trained on synthetic drives). The
seven real dashcam videos of ../shared/data/real/dashcam (no ground truth, several with real
audio) are ingested at 10 fps, longest side 640 px, and pseudo-labelled by it twice: every pair
kept, and the half whose forward and backward readings agree best (``--rank-by consistency``).
Each student starts from the teacher's weights and trains ``--steps`` more steps on the teacher's
synthetic source plus one of the pseudo-labelled pools, at a quarter of the recipe's learning
rate. Rows:

- ``teacher``: the shipped model as it is;
- ``source only``: the same fine-tuning on the synthetic source alone (what more training does
  by itself, so that the pseudo-labels' effect is the difference to it);
- ``student, no filter`` and ``student, filter``: source + the real pool's pseudo-labels.

(The flow network has no auxiliary decoders, so the audio / flow students of the XVO recipe have
no row here.) Every row is measured on the real benchmark (benchmarks/real.py: KITTI 07, its
crop, the dashcam speeds), which none of them trained on: the dashcam pool is the training pool,
so its speeds are not a held-out figure. Writes results.json and results.md to --out; a rerun
keeps the rows already measured there (more ``--seeds`` add rows).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROW = "flow-cnn-tex-exact50"
"""The learning-benchmark row of the shipped model (its data and settings)."""


def xvo(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "xvo", *args], check=True)


def pools(out: Path) -> dict[str, Path]:
    """Ingest the dashcam videos once and pseudo-label two copies (resumable)."""
    import real

    base = out / "pool"
    if not (base / "sequences").is_dir():
        xvo("ingest", str(real.DASHCAM), "--out", str(base), "--fps", "10", "--max-side", "640", "--quiet")
    roots = {"all": out / "pool-all", "filter": out / "pool-filter"}
    for name, root in roots.items():
        if not (root / "sequences").exists():
            root.mkdir(parents=True)
            (root / "sequences").symlink_to((base / "sequences").resolve(), target_is_directory=True)
        keep = ["--keep", "1.0"] if name == "all" else ["--keep", "0.5", "--rank-by", "consistency"]
        xvo("label", "--data", str(root), *keep, "--quiet")
    return roots


def train_student(name: str, pool: Path | None, steps: int, seed: int, out: Path) -> Path:
    import learning

    from xvo.config import from_dict
    from xvo.model.default import default_model_path
    from xvo.train.config import TrainConfig
    from xvo.train.trainer import train

    root, names, _ = learning.render(REPO / "out" / "bench-learning" / "data", 2, texture=True)
    fields = learning.row_config(ROW, root, names)
    if pool is not None:
        fields["data"] = [*fields["data"], {"root": str(pool), "pseudo": True}]
    optim = {**fields["optim"], "lr": fields["optim"]["lr"] / 4, "warmup_steps": 10}
    cfg = from_dict(TrainConfig, {**fields, "optim": optim, "name": name, "out": str(out / "runs" / f"{name}-s{seed}"),
                                  "epochs": 100000, "max_steps": steps, "workers": 1, "log_every": 10,
                                  "ckpt_every": 100, "seed": seed, "unc_start_step": 0,
                                  "init": str(default_model_path(check=True))}, where=name)
    return train(cfg).model_path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "out" / "real-pool-students"))
    ap.add_argument("--steps", type=int, default=400, help="fine-tuning steps of every student (default 400)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    args = ap.parse_args(argv)
    sys.path.insert(0, str(REPO / "benchmarks"))
    import real

    if not real.DASHCAM.is_dir() or not real.KITTI07.is_dir():
        print(f"{real.DASHCAM} and {real.KITTI07} are needed", file=sys.stderr)
        return 2
    from xvo.model import load_model

    out = Path(args.out)
    roots = pools(out)
    dashcam = real.decode_dashcam(out / "dashcam")
    done = out / "results.json"
    results = json.loads(done.read_text()) if done.is_file() else {}  # rows of earlier runs are kept
    if "teacher" not in results:
        results["teacher"] = real.evaluate(load_model(), dashcam=dashcam)
    for seed in args.seeds:
        for name, pool in (("source-only", None), ("student-all", roots["all"]), ("student-filter", roots["filter"])):
            if f"{name}-s{seed}" in results:
                continue
            model = load_model(train_student(name, pool, args.steps, seed, out))
            results[f"{name}-s{seed}"] = real.evaluate(model, dashcam=dashcam)
            (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    lines = ["| row | KITTI 07 trans (x const) | step | scale | yaw (x) | crop trans | crop scale | crop yaw (x) | "
             "dashcam medians (m/s) |", "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        k, c, d = r["kitti07"], r["kitti07-crop"], r.get("dashcam", {})
        speeds = " / ".join(f"{v['median']:.1f}" for v in d.values())
        lines.append(f"| {name} | {k['trans_err']:.3f} ({k['trans_ratio']:.2f}x) | {100 * k['step_err']:.1f} % | "
                     f"{k['scale']:.2f} | {k['yaw_ratio']:.3f}x | {c['trans_err']:.3f} | {c['scale']:.2f} | "
                     f"{c['yaw_ratio']:.2f}x | {speeds} |")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
