"""Which part of the picture a flow model takes its metric speed from, on real KITTI 07 frames 0-159.

    .venv/bin/python benchmarks/flow_sensitivity.py                          # the shipped model (each pair read once: no test-time mirror)
    .venv/bin/python benchmarks/flow_sensitivity.py --model A.safetensors B.safetensors

A network that reads speed from optical flow learns how much flow a metre of driving makes in each
part of the frame. Only on the road does that not depend on the street: the camera height fixes
the road's depth, while trees, facades and parked cars stand nearer or farther from one street to
the next. This probe gives each model's scale ratio (summed predicted step lengths over true,
metric, no alignment) on the real frames as they are, and with the translation's part of DIS's
flow in one region multiplied by 0.5 and by 1.5: the same drive past a scene there twice as far
or 1.5x as near (the rotation's part is kept, from the ground-truth rotation and KITTI's K at the
input size: :class:`xvo.model.peer.DepthGain`). A model that reads the road barely moves when the
regions beside and above it change. Regions at 96 x 320 as in ``flow_regions.py``.

A second probe runs on the learning benchmark's held-out synthetic drives (every other one, every
fourth pair), where the renderer's exact flow is known: the scale ratio reading DIS's flow (as in
inference), the exact flow, and DIS's flow rescaled to the exact motion's gain
(:func:`xvo.model.peer.rescale_to_exact`). DIS reads only part of the synthetic motion; a model
that reads DIS and the exact flow alike has learned to make up for DIS's shortfall when the input
looks like DIS's, and then reads DIS at the right gain (as on real texture) too far.
Writes results.json and results.md to --out.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))
GAINS = (0.5, 1.5)
BATCH = 16


def scales(model, frames: list[np.ndarray], gt: np.ndarray, K: np.ndarray) -> dict[str, float]:
    """{"as is": scale, "<region> x<k>": scale with that region's translation flow times k}."""
    import torch
    from flow_regions import REGIONS

    from xvo.data.augment import FULL, window_intrinsics
    from xvo.geometry import relative_poses, rotation_flow
    from xvo.model.peer import FLOW_UNIT, DepthGain, flow_input

    h, w = model.config.input_size
    Ki = window_intrinsics(K, FULL, frames[0].shape[:2], (h, w))
    rel = relative_poses(gt)
    true = np.linalg.norm(rel[:, :3, 3], axis=1).sum()
    cases = {"as is": None} | {f"{name} x{k}": (box, k) for name, box in REGIONS.items() for k in GAINS}
    steps = {c: 0.0 for c in cases}
    with torch.no_grad():
        for i in range(0, len(rel), BATCH):
            x = model.prepare_frames(np.stack(frames[i : i + BATCH + 1]))
            pair = torch.cat((x[:-1], x[1:]), 1)
            dis = flow_input(pair)[:, :2] * FLOW_UNIT
            R = torch.from_numpy(rel[i : i + len(pair), :3, :3])
            rot = rotation_flow(R, torch.from_numpy(Ki)[None].expand(len(pair), 3, 3), h, w).permute(0, 3, 1, 2)
            for case, spec in cases.items():
                gain = torch.ones(len(pair), 1, h, w)
                if spec is not None:
                    (y0, y1, x0, x1), k = spec
                    gain[:, :, y0:y1, x0:x1] = k
                flow = DepthGain(gain, rot.float()).apply(dis)
                t = model(pair, flow=flow).pose[:, :3].double().numpy()
                steps[case] += float(np.linalg.norm(t, axis=1).sum())
    return {c: s / true for c, s in steps.items()}


def synthetic_scales(model, root: Path, every: int = 2, step: int = 4) -> dict[str, float]:
    """{"dis": scale, "exact": scale, "dis at the exact gain": scale} on held-out synthetic drives."""
    import cv2
    import torch

    from xvo.geometry import relative_poses
    from xvo.infer import read_frames, sequence_frames
    from xvo.layout import list_sequences, read_flow, read_sequence

    h, w = model.config.input_size
    sums, true = {"dis": 0.0, "exact": 0.0, "dis at the exact gain": 0.0}, 0.0
    with torch.no_grad():
        for name in list_sequences(root)[::every]:
            rel = relative_poses(read_sequence(root, name).poses)
            frames = list(read_frames(sequence_frames(root, name)[0]))
            for i in range(0, len(rel), step):
                x = model.prepare_frames(np.stack(frames[i : i + 2]))
                pair = torch.cat((x[:1], x[1:2]), 1)
                f, valid = read_flow(root / "sequences" / name / "flow" / f"{i:06d}.png")
                f = cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) * np.array([w / f.shape[1], h / f.shape[0]],
                                                                                  np.float32)
                exact = torch.from_numpy(f).permute(2, 0, 1)[None]
                for key, kw in (("dis", {}), ("exact", {"flow": exact}),
                                ("dis at the exact gain", {"flow": exact, "rescale_dis": True})):
                    sums[key] += float(model(pair, **kw).pose[0, :3].norm())
                true += float(np.linalg.norm(rel[i, :3, 3]))
    return {k: v / true for k, v in sums.items()}


def markdown(results: dict[str, dict[str, float]]) -> str:
    from flow_regions import REGIONS

    cols = [f"{r} x{k}" for r in REGIONS for k in GAINS]
    lines = ["| model | as is | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for name, r in results.items():
        lines.append(f"| {name} | {r['as is']:.3f} | " + " | ".join(f"{r[c]:.3f}" for c in cols) + " |")
    synth = {name: r["synthetic"] for name, r in results.items() if "synthetic" in r}
    if synth:
        keys = list(next(iter(synth.values())))
        lines += ["", "Held-out synthetic drives, scale reading:", "",
                  "| model | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
        lines += [f"| {name} | " + " | ".join(f"{r[k]:.3f}" for k in keys) + " |" for name, r in synth.items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", nargs="*", default=[], help="flow-model checkpoints (default: the shipped model)")
    ap.add_argument("--synthetic", default=str(REPO / "out" / "bench-learning" / "data" / "held-out"),
                    help="held-out synthetic drives with flow labels (learning.py renders them); '' skips")
    ap.add_argument("--out", default=str(REPO / "out" / "bench-flow-sensitivity"))
    args = ap.parse_args(argv)
    import real

    from xvo.model import load_model

    if not real.KITTI07.is_dir():
        print(f"{real.KITTI07} (real KITTI 07 frames) is absent: nothing to measure", file=sys.stderr)
        return 2
    frames, gt, K = real.kitti07()
    results = {}
    for path in args.model or [None]:
        model = load_model(path).eval()
        if model.config.cnn.input != "flow" or model.config.architecture != "plain-cnn":
            print(f"{path}: not a network on optical flow (model cnn.input: flow)", file=sys.stderr)
            return 2
        r = scales(model, frames, gt, K)
        if args.synthetic and (Path(args.synthetic) / "sequences").is_dir():
            r["synthetic"] = synthetic_scales(model, Path(args.synthetic))
        results["shipped" if path is None else str(path)] = r
        print(markdown(results), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    (out / "results.md").write_text(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
