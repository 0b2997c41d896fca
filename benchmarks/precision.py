"""The bf16 accuracy guard: how far bf16 autocast moves a model's predictions from float32's.

    .venv/bin/python benchmarks/precision.py                       # the shipped default model
    .venv/bin/python benchmarks/precision.py --config paper        # the paper teacher (random init, seed 0)
    .venv/bin/python benchmarks/precision.py --model runs/a/model.safetensors --out out/bench-precision

Each test set is predicted twice through the default sequence path (``predict_frames``: each
frame's features once, channels-last where it pays), once in float32 and once under bf16
autocast (the pose/uncertainty head stays float32 in both), and compared pair by pair:

- translation difference, |t_bf16 - t_fp32| (m), mean and largest;
- rotation difference, the angle of R_fp32^T R_bf16 (deg), mean and largest;
- entropy difference (nats), mean and largest;
- the trajectories integrated from each: ATE between them (RMSE of the positions, no alignment)
  as a percentage of the float32 path's length;
- seconds a pair of each (threads as ``--threads``).

Test sets (each skipped with a reason where its data is missing): the learning benchmark's
held-out synthetic drives (``out/bench-learning/data/held-out``: ``benchmarks/learning.py``
renders them), real KITTI 07 frames 0-159 and one real dashcam video (../shared/data/real).
Writes results.json and results.md to --out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))
HELD_OUT = REPO / "out" / "bench-learning" / "data" / "held-out"
DASHCAM_VIDEO = "vankata11__road"


def compare(a, b) -> dict[str, float]:
    """Figures of prediction ``b`` (bf16) against ``a`` (float32), two TrajectoryPredictions."""
    from xvo.eval.metrics import ate, path_distances, rotation_angles

    dt = np.linalg.norm(b.relative[:, :3, 3] - a.relative[:, :3, 3], axis=1)
    dr = rotation_angles(np.swapaxes(a.relative[:, :3, :3], 1, 2) @ b.relative[:, :3, :3])
    de = np.abs(b.entropy - a.entropy)
    length = float(path_distances(a.poses)[-1])
    return {"pairs": len(dt), "translation_mean_m": float(dt.mean()), "translation_max_m": float(dt.max()),
            "rotation_mean_deg": float(dr.mean()), "rotation_max_deg": float(dr.max()),
            "entropy_mean": float(de.mean()), "entropy_max": float(de.max()), "path_m": length,
            "ate_m": ate(a.poses, b.poses), "ate_percent": 100.0 * ate(a.poses, b.poses) / max(length, 1e-9)}


def test_sets(frames_limit: int, cache: Path) -> tuple[dict[str, list[np.ndarray]], dict[str, str]]:
    """name -> frames of every test set that is here, and name -> why a missing one is skipped."""
    import real

    from xvo.infer import read_frames, sequence_frames

    sets, skipped = {}, {}
    if HELD_OUT.is_dir():
        from xvo.layout import list_sequences

        for seq in list_sequences(HELD_OUT):
            files, _ = sequence_frames(HELD_OUT, seq)
            sets[f"held-out/{seq}"] = list(read_frames(files[:frames_limit]))
    else:
        skipped["held-out"] = f"{HELD_OUT} is missing (benchmarks/learning.py renders it)"
    if real.KITTI07.is_dir():
        sets["kitti07"] = real.kitti07()[0][:frames_limit]
    else:
        skipped["kitti07"] = f"{real.KITTI07} is missing"
    video = real.DASHCAM / f"{DASHCAM_VIDEO}.mp4"
    if video.is_file():
        from xvo.data.ingest import IngestOptions, ingest_video

        # decoded as benchmarks/real.py and `xvo run` decode it: 10 fps, longest side 640
        done = ingest_video(video, cache, options=IngestOptions(fps=real.FPS, max_side=real.MAX_SIDE, audio=False))
        sets[f"dashcam/{DASHCAM_VIDEO}"] = list(read_frames(sequence_frames(cache, done.seq)[0][:frames_limit]))
    else:
        skipped["dashcam"] = f"{video} is missing"
    return sets, skipped


def markdown(results: dict) -> str:
    lines = [f"Model: {results['model']}; {results['cpu']}; torch {results['torch']}, {results['threads']} threads, "
             f"{results['date']}.", "",
             "| test set | pairs | translation diff mean / max (m) | rotation diff mean / max (deg) | entropy diff mean / max "
             "| ATE between the two (% of path) | float32 s/pair | bf16 s/pair |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in results["sets"].items():
        lines.append(f"| {name} | {r['pairs']} | {r['translation_mean_m']:.1e} / {r['translation_max_m']:.1e} | "
                     f"{r['rotation_mean_deg']:.1e} / {r['rotation_max_deg']:.1e} | {r['entropy_mean']:.1e} / "
                     f"{r['entropy_max']:.1e} | {r['ate_percent']:.3f} | {r['float32_s_pair']:.4f} | {r['bf16_s_pair']:.4f} |")
    lines += [f"- {k}: skipped, {v}" for k, v in results["skipped"].items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from xvo.fileio import write_json_atomic
    from xvo.infer import predict_frames
    from xvo.model import build_model, load_model, model_config
    from xvo.model.runtime import cpu_description

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", help="a checkpoint (default: the shipped model)")
    p.add_argument("--config", help="a model preset with random weights (seed 0) instead of a checkpoint")
    p.add_argument("--frames", type=int, default=160, help="frames of each test set (default 160)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default="out/bench-precision")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.config:
        torch.manual_seed(0)
        model, name = build_model(model_config(args.config)).eval(), f"{args.config} (random init, seed 0)"
    else:
        model, name = load_model(args.model).eval(), args.model or "the shipped default model"
    out = Path(args.out)
    sets, skipped = test_sets(args.frames, out / "decoded")
    results = {"model": name, "cpu": cpu_description(), "torch": torch.__version__, "threads": args.threads,
               "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "sets": {}, "skipped": skipped}
    for set_name, frames in sets.items():
        preds, secs = {}, {}
        for precision in ("float32", "bf16"):
            predict_frames(model, frames[:3], precision=precision)  # warm-up: oneDNN picks its kernels
            t = time.perf_counter()
            preds[precision] = predict_frames(model, frames, batch_size=8, precision=precision)
            secs[precision] = (time.perf_counter() - t) / (len(frames) - 1)
        row = {**compare(preds["float32"], preds["bf16"]), **{f"{k}_s_pair": v for k, v in secs.items()}}
        results["sets"][set_name] = row
        print(json.dumps({"set": set_name, **row}), flush=True)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "results.json", results)
    (out / "results.md").write_text(markdown(results))
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
