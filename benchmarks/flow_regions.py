"""Where in the picture the flow is, per metre driven: real KITTI 07 against the synthetic world.

    .venv/bin/python benchmarks/flow_regions.py                     # KITTI 07 + the held-out drives
    .venv/bin/python benchmarks/flow_regions.py --synthetic out/bench-learning/data/train-texture-streets

A network that reads speed from optical flow learns how many pixels of flow a metre of driving
makes in each part of the picture. Where real streets make more (closer parked cars and houses),
it reads real drives too fast. Per image region, this probe gives the median over near-straight
moving pairs (step > 0.2 m, yaw < 0.3 deg) of the median flow magnitude in the region (px at the
flow-cnn input, 96 x 320) divided by the true step length (m):

- for real KITTI 07 frames 0-159: DIS flow (what the network reads there);
- for each synthetic dataset given: DIS flow and the renderer's exact flow (its flow labels).

Regions (rows, columns at 96 x 320): ``road`` the road just ahead (62-96, 110-210), ``left`` and
``right`` the lower two thirds of the side strips (15-96, 0-70 and 250-320), ``far`` the centre
above the road (15-50, 110-210), ``top`` the upper third, whole width (0-33: trees, facades, sky). Writes results.json and results.md to --out.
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
SIZE = (96, 320)
REGIONS = {"road": (62, 96, 110, 210), "left": (15, 96, 0, 70), "right": (15, 96, 250, 320),
           "far": (15, 50, 110, 210), "top": (0, 33, 0, 320)}
"""(row0, row1, col0, col1) at SIZE."""
MIN_STEP, MAX_YAW = 0.2, 0.3  # m, deg a pair: moving, nearly straight (flow from translation)


def _grey(frame: np.ndarray) -> np.ndarray:
    import cv2

    g = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) if frame.ndim == 3 else frame
    return cv2.resize(g, SIZE[::-1], interpolation=cv2.INTER_AREA)


def _pairs(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(indices of the pairs that count, their step lengths in m)."""
    from xvo.geometry import relative_poses

    rel = relative_poses(poses)
    step = np.linalg.norm(rel[:, :3, 3], axis=1)
    yaw = np.degrees(np.abs(np.arctan2(rel[:, 0, 2], rel[:, 2, 2])))
    keep = np.nonzero((step > MIN_STEP) & (yaw < MAX_YAW))[0]
    return keep, step[keep]


def _per_metre(magnitudes: list[np.ndarray], steps: np.ndarray) -> dict[str, float]:
    """Median over pairs of (median |flow| in each region) / step."""
    out = {}
    for name, (y0, y1, x0, x1) in REGIONS.items():
        out[name] = float(np.median([np.median(m[y0:y1, x0:x1]) / s for m, s in zip(magnitudes, steps, strict=True)]))
    return out


def dis_magnitudes(frames: list[np.ndarray], pairs: np.ndarray) -> list[np.ndarray]:
    from xvo.model.dis import dis_flow

    return [np.linalg.norm(dis_flow(_grey(frames[i])[None], _grey(frames[i + 1])[None])[0], axis=-1) for i in pairs]


def streets(root: Path, every: int) -> dict[str, list[str]]:
    """Every ``every``-th sequence of a synthetic dataset by its road cross-section (meta.json)."""
    from xvo.layout import list_sequences, read_meta

    groups: dict[str, list[str]] = {}
    for name in list_sequences(root)[::every]:
        street = read_meta(root / "sequences" / name / "meta.json").get("generation", {}).get("street", "avenue")
        groups.setdefault(street, []).append(name)
    return groups


def synthetic(root: Path, names: list[str]) -> dict[str, dict[str, float]]:
    """DIS and exact flow per metre over the sequences ``names`` of a synthetic dataset."""
    import cv2

    from xvo.infer import read_frames, sequence_frames
    from xvo.layout import read_flow, read_sequence

    dis, exact, steps = [], [], []
    for name in names:
        keep, step = _pairs(read_sequence(root, name).poses)
        frames = list(read_frames(sequence_frames(root, name)[0]))
        dis += dis_magnitudes(frames, keep)
        for i in keep:
            flow, _ = read_flow(root / "sequences" / name / "flow" / f"{i:06d}.png")
            sx, sy = SIZE[1] / flow.shape[1], SIZE[0] / flow.shape[0]
            flow = cv2.resize(flow, SIZE[::-1], interpolation=cv2.INTER_AREA) * np.array([sx, sy], np.float32)
            exact.append(np.linalg.norm(flow, axis=-1))
        steps.append(step)
    s = np.concatenate(steps)
    return {"pairs": int(len(s)), "dis": _per_metre(dis, s), "exact": _per_metre(exact, s)}


def markdown(results: dict) -> str:
    cols = list(REGIONS)
    lines = ["| frames | flow | pairs | " + " | ".join(f"{c} (px/m)" for c in cols) + " | left / right |",
             "|---|---|---|" + "---|" * (len(cols) + 1)]
    for name, r in results.items():
        for kind in ("dis", "exact"):
            if kind in r:
                v = r[kind]
                lines.append(f"| {name} | {kind} | {r['pairs']} | " + " | ".join(f"{v[c]:.2f}" for c in cols)
                             + f" | {v['left'] / v['right']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--synthetic", nargs="*", default=[str(REPO / "out" / "bench-learning" / "data" / "held-out")],
                    help="synthetic dataset roots (default: the learning benchmark's held-out drives)")
    ap.add_argument("--every", type=int, default=1, help="every N-th sequence of each synthetic root")
    ap.add_argument("--out", default=str(REPO / "out" / "bench-flow-regions"))
    args = ap.parse_args(argv)
    import real

    results = {}
    if real.KITTI07.is_dir():
        frames, gt, _ = real.kitti07()
        keep, step = _pairs(gt)
        results["real KITTI 07"] = {"pairs": int(len(keep)), "dis": _per_metre(dis_magnitudes(frames, keep), step)}
    else:
        print(f"skipped real KITTI 07: {real.KITTI07} is missing", file=sys.stderr)
    for root in map(Path, args.synthetic):
        if not (root / "sequences").is_dir():
            print(f"skipped {root}: not a dataset root", file=sys.stderr)
            continue
        for street, names in streets(root, args.every).items():
            results[f"{root.name}, {street}"] = synthetic(root, names)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    (out / "results.md").write_text(markdown(results))
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
