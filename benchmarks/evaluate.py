"""Benchmark ``xvo.eval`` against a straightforward kitti-odom-eval / evo-style implementation.

All of KITTI 00-10 (ground truth from ../shared/data) against a perturbed ground truth
(noisy relative poses, re-integrated), with both protocols, every metric: t_rel, r_rel, the
ATE and RPE (translation, rotation) statistics (rmse, mean, median, std, min, max, sse)
and the scale error. The reference below reads the same files with ``numpy.loadtxt`` and
loops in Python: over segments (and over frames to find each segment's end) the way
kitti-odom-eval does, over frames and frame pairs the way evo does (one 4x4 inverse per
pose, the rotation angle of each RPE error through scipy's ``Rotation``, as evo). tests/eval
also use it to cross-check the vectorised metrics.

    .venv/bin/python benchmarks/evaluate.py [--data ../shared/data] [--repeat 5]
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)
STEP = 10
KITTI_SEQS = [f"{i:02d}" for i in range(11)]


# ----------------------------------------------------------------------------- reference


def ref_trajectory_distances(poses: np.ndarray) -> list[float]:
    dist = [0.0]
    for i in range(1, len(poses)):
        dx, dy, dz = poses[i, :3, 3] - poses[i - 1, :3, 3]
        dist.append(dist[i - 1] + math.sqrt(dx * dx + dy * dy + dz * dz))
    return dist


def ref_last_frame_from_segment_length(dist: list[float], first_frame: int, length: float) -> int:
    for i in range(first_frame, len(dist)):
        if dist[i] > dist[first_frame] + length:
            return i
    return -1


def ref_rotation_error(E: np.ndarray) -> float:
    d = 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)
    return math.acos(max(min(d, 1.0), -1.0))


def ref_translation_error(E: np.ndarray) -> float:
    dx, dy, dz = E[0, 3], E[1, 3], E[2, 3]
    return math.sqrt(dx * dx + dy * dy + dz * dz)


def ref_sequence_errors(gt: np.ndarray, pred: np.ndarray) -> list[tuple[int, float, float, float]]:
    """[(first_frame, r_err rad/m, t_err 1/1, length)] in the devkit's order."""
    dist = ref_trajectory_distances(gt)
    errors = []
    for first in range(0, len(gt), STEP):
        for length in LENGTHS:
            last = ref_last_frame_from_segment_length(dist, first, length)
            if last == -1:
                continue
            delta_gt = np.linalg.inv(gt[first]) @ gt[last]
            delta_pred = np.linalg.inv(pred[first]) @ pred[last]
            E = np.linalg.inv(delta_pred) @ delta_gt
            errors.append((first, ref_rotation_error(E) / length, ref_translation_error(E) / length, float(length)))
    return errors


def ref_read(path: Path) -> np.ndarray:
    """A KITTI file through numpy.loadtxt -> (N, 4, 4)."""
    rows = np.loadtxt(path)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :] = rows.reshape(-1, 3, 4)
    return T


def ref_statistics(errors: list[float]) -> dict[str, float]:
    e = np.array(errors)
    return {"rmse": math.sqrt(float(np.mean(e**2))), "mean": float(np.mean(e)), "median": float(np.median(e)),
            "std": float(np.std(e)), "min": float(np.min(e)), "max": float(np.max(e)), "sse": float(np.sum(e**2))}


def ref_ate(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    g0, p0 = np.linalg.inv(gt[0]), np.linalg.inv(pred[0])
    errs = []
    for i in range(len(gt)):
        d = (p0 @ pred[i])[:3, 3] - (g0 @ gt[i])[:3, 3]
        errs.append(math.sqrt(float(d @ d)))
    return ref_statistics(errs)


def ref_rpe(gt: np.ndarray, pred: np.ndarray) -> tuple[dict[str, float], dict[str, float]]:
    from scipy.spatial.transform import Rotation

    t_errs, r_errs = [], []
    for i in range(len(gt) - 1):
        E = np.linalg.inv(np.linalg.inv(gt[i]) @ gt[i + 1]) @ (np.linalg.inv(pred[i]) @ pred[i + 1])
        t_errs.append(ref_translation_error(E))
        r_errs.append(math.degrees(Rotation.from_matrix(E[:3, :3]).magnitude()))
    return ref_statistics(t_errs), ref_statistics(r_errs)


def ref_scale_error(gt: np.ndarray, pred: np.ndarray, eps: float = 1e-4) -> float | None:
    errs = []
    for i in range(len(gt) - 1):
        g = ref_translation_error(np.linalg.inv(gt[i]) @ gt[i + 1])
        p = ref_translation_error(np.linalg.inv(pred[i]) @ pred[i + 1])
        if g <= 0.01:
            continue
        errs.append(1.0 - min((g + eps) / (p + eps), (p + eps) / (g + eps)))
    return sum(errs) / len(errs) if errs else None


def ref_evaluate(gts: dict[str, np.ndarray], preds: dict[str, np.ndarray], protocol: str) -> dict:
    """Per sequence t_rel %, r_rel deg/100 m, ate, rpe, se, and the mean under ``protocol``."""
    seqs, pooled = {}, []
    for s in gts:
        errs = ref_sequence_errors(gts[s], preds[s])
        pooled += errs
        row = {"t_rel": None, "r_rel": None}
        if errs:
            row["t_rel"] = sum(e[2] for e in errs) / len(errs) * 100
            row["r_rel"] = sum(e[1] for e in errs) / len(errs) * 180 / math.pi * 100
        row["ate_stats"] = ref_ate(gts[s], preds[s])
        row["ate"] = row["ate_stats"]["rmse"]
        row["rpe_t_stats"], row["rpe_r_stats"] = ref_rpe(gts[s], preds[s])
        row["rpe_t"], row["rpe_r"] = row["rpe_t_stats"]["mean"], row["rpe_r_stats"]["mean"]
        row["scale_error"] = ref_scale_error(gts[s], preds[s])
        seqs[s] = row
    if protocol == "devkit":
        mean_t = sum(e[2] for e in pooled) / len(pooled) * 100
        mean_r = sum(e[1] for e in pooled) / len(pooled) * 180 / math.pi * 100
    else:
        ts = [r["t_rel"] for r in seqs.values() if r["t_rel"] is not None]
        rs = [r["r_rel"] for r in seqs.values() if r["r_rel"] is not None]
        mean_t, mean_r = sum(ts) / len(ts), sum(rs) / len(rs)
    return {"sequences": seqs, "mean": {"t_rel": mean_t, "r_rel": mean_r}}


# ----------------------------------------------------------------------------- benchmark


def perturb(gt: np.ndarray, seed: int = 0) -> np.ndarray:
    """A drifting estimate of ``gt``: relative poses with rotation noise (0.05 deg), a 2 %
    scale jitter and 1 cm translation noise, re-integrated."""
    from xvo.geometry import integrate_relative, make_pose, so3_exp

    rng = np.random.default_rng(seed)
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    n = len(rel)
    noise = make_pose(so3_exp(rng.normal(0, math.radians(0.05), (n, 3))), rng.normal(0, 0.01, (n, 3)))
    noisy = rel @ noise
    noisy[:, :3, 3] *= 1.0 + rng.normal(0, 0.02, (n, 1))
    return integrate_relative(noisy, gt[0])


def max_difference(ours: dict, ref: dict) -> float:
    """Largest absolute difference of any figure but the sse (a sum over thousands of pairs)."""
    worst = 0.0
    for s, row in ref["sequences"].items():
        for k, v in row.items():
            if isinstance(v, dict):
                worst = max([worst, *(abs(ours["sequences"][s][k][q] - x) for q, x in v.items() if q != "sse")])
            elif v is not None:
                worst = max(worst, abs(ours["sequences"][s][k] - v))
    for k, v in ref["mean"].items():
        worst = max(worst, abs(ours["mean"][k] - v))
    return worst


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def ref_from_files(gt_dir: Path, pred_dir: Path, protocol: str) -> dict:
    """The reference from the files: numpy.loadtxt, then :func:`ref_evaluate`."""
    gts = {s: ref_read(gt_dir / f"{s}.txt") for s in KITTI_SEQS}
    preds = {s: ref_read(pred_dir / f"{s}.txt") for s in KITTI_SEQS}
    return ref_evaluate(gts, preds, protocol)


def main(argv: list[str] | None = None) -> int:
    from xvo.eval import evaluate
    from xvo.trajectory import orthonormalize, read_kitti, write_kitti

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs of the vectorised version (best kept)")
    ap.add_argument("--ref-repeat", type=int, default=1, help="timed runs of the reference (best kept)")
    args = ap.parse_args(argv)
    kitti = args.data / "trajectories" / "kitti"
    if not kitti.is_dir():
        print(f"KITTI ground truth not found in {kitti}", file=sys.stderr)
        return 2
    gts = {s: read_kitti(kitti / f"{s}.txt") for s in KITTI_SEQS}
    preds = {s: perturb(g, seed=i) for i, (s, g) in enumerate(gts.items())}
    frames = sum(len(g) for g in gts.values())
    print(f"KITTI 00-10: {frames} frames, perturbed ground truth as prediction")

    with tempfile.TemporaryDirectory() as tmp:
        pred_dir = Path(tmp)
        for s, p in preds.items():
            write_kitti(pred_dir / f"{s}.txt", p)
        for protocol in ("xvo", "devkit"):
            ours = evaluate(kitti, pred_dir, protocol=protocol)
            t_arrays = best_of(lambda p=protocol: evaluate(gts, preds, protocol=p), args.repeat)
            t_files = best_of(lambda p=protocol: evaluate(kitti, pred_dir, protocol=p), args.repeat)
            ref = None

            def reference(p=protocol):
                nonlocal ref
                ref = ref_from_files(kitti, pred_dir, p)

            t_ref = best_of(reference, args.ref_repeat)
            diff = max_difference(ours, ref)
            # the same reference on the orthonormalised rotations xvo evaluates: rounding only
            same_in = ref_evaluate({s: orthonormalize(g) for s, g in gts.items()},
                                   {s: orthonormalize(p) for s, p in preds.items()}, protocol)
            diff_same = max_difference(ours, same_in)
            cli = [str(Path(sys.executable).with_name("xvo")), "evaluate", "--gt", str(kitti),
                   "--pred", str(pred_dir), "--protocol", protocol]
            t_cli = best_of(lambda c=cli: subprocess.run(c, check=True, capture_output=True), 3)
            m = ours["mean"]
            print(
                f"{protocol:6s}: t_rel {m['t_rel']:.4f} %  r_rel {m['r_rel']:.4f} deg/100m  ate {m['ate']:.3f} m  "
                f"rpe_r {m['rpe_r']:.5f} deg  se {m['scale_error']:.4f}\n"
                f"        xvo.eval on arrays {t_arrays:.3f} s, from files (read + evaluate) {t_files:.3f} s; "
                f"reference from files (loadtxt + loops) {t_ref:.2f} s -> {t_ref / t_files:.0f}x (files), "
                f"{t_ref / t_arrays:.0f}x (arrays)\n"
                f"        max |difference| {diff:.2e} (raw file rotations in the reference), "
                f"{diff_same:.2e} (orthonormalised in both)\n"
                f"        `xvo evaluate` on the two directories (process start to exit) {t_cli:.2f} s"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
