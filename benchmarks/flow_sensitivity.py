"""Which part of the picture a flow model takes its metric speed from, on real KITTI 07 frames 0-159.

    .venv/bin/python benchmarks/flow_sensitivity.py                          # the shipped model
    .venv/bin/python benchmarks/flow_sensitivity.py --model A.safetensors B.safetensors

A network that reads speed from optical flow learns how much flow a metre of driving makes in each
part of the frame. Only on the road does that not depend on the street: the camera height fixes
the road's depth, while trees, facades and parked cars stand nearer or farther from one street to
the next. This probe gives each model's scale ratio (summed predicted step lengths over true,
metric, no alignment) on the real frames as they are, and with the translation's part of DIS's
flow in one region multiplied by 0.5 and by 1.5: the same drive past a scene there twice as far
or 1.5x as near (the rotation's part is kept, from the ground-truth rotation and KITTI's K at the
input size: :class:`xvo.model.peer.DepthGain`). A model that reads the road barely moves when the
regions beside and above it change. Regions at 96 x 320 as in ``flow_regions.py``. Writes
results.json and results.md to --out.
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


def markdown(results: dict[str, dict[str, float]]) -> str:
    from flow_regions import REGIONS

    cols = [f"{r} x{k}" for r in REGIONS for k in GAINS]
    lines = ["| model | as is | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for name, r in results.items():
        lines.append(f"| {name} | {r['as is']:.3f} | " + " | ".join(f"{r[c]:.3f}" for c in cols) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", nargs="*", default=[], help="flow-model checkpoints (default: the shipped model)")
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
        results["shipped" if path is None else str(path)] = scales(model, frames, gt, K)
        print(markdown(results), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    (out / "results.md").write_text(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
