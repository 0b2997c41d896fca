"""The real-data benchmark: how well a model reads motion from REAL frames, at metric scale.

    .venv/bin/python benchmarks/real.py --model runs/a/model.safetensors --model runs/b/model.safetensors
    .venv/bin/python benchmarks/real.py --default                 # the model the package ships
    .venv/bin/python benchmarks/real.py --model M --mirror --no-dashcam --no-classical
    .venv/bin/python benchmarks/real.py --model A --model B --model C --ensemble   # ... and their average
    .venv/bin/python benchmarks/real.py --default --fit stretch   # frames squashed to the input's shape

Real test sets (../shared/data/real):

- KITTI 07, frames 0-159 (grey camera, ground truth from trajectories/kitti/07.txt): 90.6 m, a
  slow start, a 90 deg left turn and a right turn. Validation only: never trained on, never used
  to pick settings frame by frame.
- The same frames cropped to their central 60 % in width and height: the same drive seen
  through a lens of 1.67x the focal length, the calibration-free claim on real pixels.
- The same frames read every 2nd and every 4th frame (``kitti07-gap2``, ``kitti07-gap4``): the
  same road driven 2x and 4x as fast (11 and 23 m/s on average), the speeds of arterial roads
  and highways, where a model that reads every step towards a typical one falls short.
- Seven dashcam videos without ground truth, decoded at 10 fps (longest side 640 px, as
  ``xvo run`` decodes): the predicted speed over time (plot), its range, its largest jump from
  one pair to the next, and how often it goes backwards.

For the KITTI sets every figure is metric with no alignment (:func:`xvo.eval.pairs.real_clip_figures`):
per-pair translation error, step-length error, scale (sum of predicted step lengths over the
true), yaw error against predicting no rotation, ATE (none and sim3), next to the constant-motion
baseline: the mean step of the real trajectories the learning benchmark's training drives follow
(KITTI 00-06 and 08, nuScenes, Argoverse 2), 0.21 m a pair on KITTI 07.

The classical reference: DIS optical flow at full resolution, then the essential matrix with the
TRUE KITTI intrinsics (RANSAC, OpenCV). It is up to scale, so it gives rotation and the direction
of travel only; the mean of its per-pair rotation and yaw errors is the bar a calibration-free
network should reach. Writes results.json, results.md and speeds.png to --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import platform
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
KITTI07 = SHARED / "real" / "kitti07"
DASHCAM = SHARED / "real" / "dashcam"
CROP = 0.6
GAPS = (2, 4)
"""Frame gaps of the faster-driving sets: KITTI 07 read every 2nd / 4th frame is the same road
driven 2x / 4x as fast (11 and 23 m/s on average at 10 fps; a highway is driven at 20-30 m/s)."""
FPS = 10.0
MAX_SIDE = 640


def kitti07() -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """The 160 real KITTI 07 frames (grey -> RGB, uint8), their ground-truth poses and the camera's K."""
    from xvo.infer import read_frames
    from xvo.trajectory import read_trajectory

    frames = list(read_frames(sorted((KITTI07 / "image_0").glob("*.png"))))
    gt = read_trajectory(SHARED / "trajectories" / "kitti" / "07.txt").poses[: len(frames)]
    p0 = next(line for line in (KITTI07 / "calib.txt").read_text().splitlines() if line.startswith("P0"))
    P = np.array(p0.split()[1:], np.float64).reshape(3, 4)
    return frames, gt, P[:, :3]


def baseline_rel(n: int, gap: int = 1) -> np.ndarray:
    """(n, 4, 4): the constant-motion baseline, the mean step of the learning benchmark's training
    trajectories (real KITTI, nuScenes and Argoverse 2 slices; no rendering needed), taken ``gap``
    times for pairs ``gap`` frames apart."""
    from xvo.eval.pairs import constant_prediction

    step = constant_prediction(_training_steps(), n)
    return np.stack([np.linalg.matrix_power(T, gap) for T in step])


@functools.lru_cache(maxsize=1)
def _training_steps() -> np.ndarray:
    """(M, 4, 4): every relative pose of the learning benchmark's training trajectories (read once)."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    from learning import recipe

    from xvo.geometry import relative_poses

    train, _, _ = recipe()
    return np.concatenate([relative_poses(j.trajectory) for j in train])


def classical(frames: list[np.ndarray], K: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """DIS flow + essential matrix with the true intrinsics: per-pair rotation / yaw / direction errors."""
    import cv2

    from xvo.eval.metrics import rotation_angles
    from xvo.geometry import relative_poses, rotation_to_euler
    from xvo.model.dis import dis_flow, rgb_to_grey

    gt_rel = relative_poses(gt)
    grey = rgb_to_grey(np.stack(frames))
    h, w = grey.shape[1:]
    ys, xs = np.mgrid[8 : h - 8 : 6, 8 : w - 8 : 6]
    pts1 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    rot, yaw, direction = [], [], []
    for i in range(len(gt_rel)):
        flow = dis_flow(grey[i : i + 1], grey[i + 1 : i + 2])[0]
        pts2 = pts1 + flow[pts1[:, 1].astype(int), pts1[:, 0].astype(int)]
        E, inl = cv2.findEssentialMat(pts1, pts2, K, method=cv2.RANSAC, prob=0.999, threshold=0.5)
        if E is None or E.shape != (3, 3):
            R, t = np.eye(3), np.array([0.0, 0.0, 1.0])
        else:
            _, R, t, _ = cv2.recoverPose(E, pts1, pts2, K, mask=inl)
            t = t.ravel()
        # recoverPose gives x2 = R x1 + t (frame 1 -> frame 2 coordinates); the relative pose
        # camera 1 -> camera 2 (camera-to-world convention) is its inverse.
        R_rel, t_rel = R.T, -R.T @ t
        g = gt_rel[i]
        rot.append(float(np.degrees(rotation_angles((R_rel.T @ g[:3, :3])[None])[0])))
        yaw.append(abs(float(rotation_to_euler(R_rel[None], degrees=True)[0, 1]
                             - rotation_to_euler(g[None, :3, :3], degrees=True)[0, 1])))
        gl = np.linalg.norm(g[:3, 3])
        if gl > 0.05:  # a direction needs motion
            c = float(np.clip(t_rel @ g[:3, 3] / (np.linalg.norm(t_rel) * gl), -1, 1))
            direction.append(float(np.degrees(np.arccos(c))))
    return {"rot_err_mean": float(np.mean(rot)),
            "rot_err_median": float(np.median(rot)), "yaw_err": float(np.mean(yaw)),
            "yaw_err_median": float(np.median(yaw)), "direction_err_median": float(np.median(direction)),
            "pairs": len(gt_rel)}


def decode_dashcam(cache: Path) -> dict[str, tuple[list[Path], np.ndarray]]:
    """name -> (frame files, times) of every dashcam video, decoded once into ``cache``."""
    from xvo.data.ingest import IngestOptions, ingest_video
    from xvo.infer import sequence_frames

    out = {}
    for video in sorted(DASHCAM.glob("*.mp4")):
        res = ingest_video(video, cache, options=IngestOptions(fps=FPS, max_side=MAX_SIDE, audio=False))
        out[video.stem] = sequence_frames(cache, res.seq)
    return out


def predict_relative(models: list, frames: Callable[[], Iterable[np.ndarray]], mirror: bool | None = None,
                     times: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) relative poses and (N,) entropies of one model, or of an ensemble: its members'
    translations and entropies averaged, their rotations averaged and projected onto SO(3).
    ``frames()`` gives the frames afresh for each member (a video streams from disk each time)."""
    from xvo.geometry import make_pose, project_to_so3
    from xvo.infer import predict_frames

    preds = [predict_frames(m, frames(), batch_size=16, mirror=mirror, times=times) for m in models]
    if len(preds) == 1:
        return preds[0].relative, preds[0].entropy
    R = project_to_so3(np.mean([p.relative[:, :3, :3] for p in preds], 0))
    return make_pose(R, np.mean([p.relative[:, :3, 3] for p in preds], 0)), np.mean([p.entropy for p in preds], 0)


def evaluate(model, mirror: bool | None = None, dashcam: dict | None = None) -> dict:
    """The real benchmark of one model (or a list of them: their ensemble, :func:`predict_relative`):
    {"kitti07": figures, "kitti07-crop": figures, "dashcam": {video: speed figures and speeds}}
    (the last where ``dashcam`` is given)."""
    from xvo.eval.pairs import real_clip_figures, speed_figures, speeds
    from xvo.geometry import integrate_relative, relative_poses
    from xvo.infer import read_frames
    from xvo.model.frames import centre_crop

    models = model if isinstance(model, list) else [model]
    frames, gt, K = kitti07()
    out: dict = {}
    sets = [("kitti07", frames, gt, 1), ("kitti07-crop", centre_crop(frames, CROP)[0], gt, 1)]
    sets += [(f"kitti07-gap{k}", frames[::k], gt[::k], k) for k in GAPS]
    for tag, fr, poses, gap in sets:
        gt_rel = relative_poses(poses)
        rel, entropy = predict_relative(models, lambda fr=fr: fr, mirror)
        out[tag] = {**real_clip_figures(rel, gt_rel, baseline_rel(len(gt_rel), gap)),
                    "mean_entropy": float(np.mean(entropy)),
                    "path_xz": np.round(integrate_relative(rel)[:, [0, 2], 3], 3).tolist()}  # top-down, for the plot
    if dashcam:
        out["dashcam"] = {}
        for name, (files, times) in dashcam.items():
            rel, _ = predict_relative(models, lambda files=files: read_frames(files), mirror, times)
            out["dashcam"][name] = {**speed_figures(rel, times),
                                    "speeds": [round(v, 3) for v in speeds(rel, times).tolist()],
                                    "times": [round(t, 3) for t in times[1:].tolist()]}
    return out


def plot_speeds(results: dict, path: Path) -> None:
    """One panel per dashcam video: each model's predicted speed over time."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    videos = sorted({v for r in results["models"].values() for v in r.get("dashcam", {})})
    if not videos:
        return
    cols = 2
    rows = (len(videos) + cols - 1) // cols
    fig = Figure(figsize=(12, 2.6 * rows))
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, video in zip(axes, videos, strict=False):
        for name, r in results["models"].items():
            d = r.get("dashcam", {}).get(video)
            if d:
                ax.plot(d["times"], d["speeds"], lw=1.2, label=name)
        ax.set_title(video, fontsize=9)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("speed (m/s)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    for ax in axes[len(videos):]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7)
    fig.suptitle("Predicted speed on real dashcam videos (no ground truth; 10 fps)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_paths(results: dict, path: Path) -> None:
    """KITTI 07 and its crop seen from above: the ground truth and each model's path (metric, no
    alignment: a path too long or turned too sharply shows as such)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    _, gt, _ = kitti07()
    fig = Figure(figsize=(11, 5))
    FigureCanvasAgg(fig)
    for ax, (tag, title) in zip(fig.subplots(1, 2), (("kitti07", "KITTI 07, frames 0-159"),
                                                     ("kitti07-crop", "the same, centre 60 % crop")), strict=True):
        ax.plot(gt[:, 0, 3], gt[:, 2, 3], "k-", lw=2.5, alpha=0.6, label="ground truth")
        for name, r in results["models"].items():
            xz = np.asarray(r[tag].get("path_xz", []))
            if len(xz):
                ax.plot(xz[:, 0], xz[:, 1], lw=1.4, label=f"{name} (scale {r[tag]['scale']:.2f})")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Predicted paths on real frames (metric, no alignment)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def markdown(results: dict) -> str:
    lines = ["| model | test | trans err (m) | const (m) | ratio | step err (%) | scale | step corr | "
             "step line (m) | yaw err (deg) | no-rot (deg) | yaw ratio | ATE (m) | ATE sim3 (m) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results["models"].items():
        for tag in ("kitti07", "kitti07-crop", *(f"kitti07-gap{k}" for k in GAPS)):
            if tag not in r:  # results written before the frame-gap sets
                continue
            f = r[tag]
            lines.append(f"| {name} | {tag} | {f['trans_err']:.3f} | {f['trans_err_const']:.3f} | "
                         f"{f['trans_ratio']:.2f} | {100 * f['step_err']:.1f} | {f['scale']:.2f} | "
                         f"{f['step_corr']:.2f} | {f.get('step_intercept', float('nan')):.2f} + "
                         f"{f.get('step_slope', float('nan')):.2f} x true | {f['yaw_err']:.3f} | {f['yaw_err_zero']:.3f} | "
                         f"{f['yaw_ratio']:.3f} | {f['ate']:.2f} | {f['ate_sim3']:.2f} |")
    for tag, c in results.get("classical", {}).items():
        lines.append(f"| classical (DIS + E, true K) | {tag} | - | - | - | - | - | - | - | {c['yaw_err']:.3f} | "
                     f"- | - | - | - |  (rotation {c['rot_err_median']:.3f} deg median, direction "
                     f"{c['direction_err_median']:.1f} deg median)")
    videos = sorted({v for r in results["models"].values() for v in r.get("dashcam", {})})
    if videos:
        lines += ["", "| model | video | median speed (m/s) | p5-p95 (m/s) | max jump (m/s) | jumps > 3 m/s | backwards |",
                  "|---|---|---|---|---|---|---|"]
        for name, r in results["models"].items():
            for v in videos:
                d = r.get("dashcam", {}).get(v)
                if d:
                    lines.append(f"| {name} | {v} | {d['median']:.1f} | {d['p5']:.1f}-{d['p95']:.1f} | "
                                 f"{d['max_jump']:.2f} | {100 * d['jumps_over_limit']:.1f} % | "
                                 f"{100 * d['backwards']:.1f} % |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", action="append", default=[], metavar="CKPT", help="a checkpoint (repeatable)")
    ap.add_argument("--name", action="append", default=[], help="a display name per --model")
    ap.add_argument("--default", action="store_true", help="also the model the package ships")
    ap.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=None,
                    help="average each pair with its mirror or not (xvo run --mirror); default: each model's "
                         "own test_time_mirror, as xvo run reads it")
    ap.add_argument("--ensemble", action="store_true",
                    help="also the ensemble of every --model (their per-pair predictions averaged)")
    ap.add_argument("--fit", choices=("stretch", "crop"),
                    help="read every model's frames through this fit instead of its own input_fit (crop: a "
                         "frame of another shape through its centred band of the input's aspect ratio)")
    ap.add_argument("--no-dashcam", action="store_true")
    ap.add_argument("--no-classical", action="store_true")
    ap.add_argument("--out", default=str(REPO / "out" / "bench-real"))
    args = ap.parse_args(argv)
    if not KITTI07.is_dir():
        print(f"skipped: {KITTI07} (the real KITTI 07 frames) is absent", file=sys.stderr)
        return 0
    import torch

    from xvo.model import load_model

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    models = [(args.name[i] if i < len(args.name) else Path(m).parent.name or Path(m).stem, m)
              for i, m in enumerate(args.model)]
    if args.default:
        from xvo.model.default import default_model_path

        models.append(("default", str(default_model_path())))
    dashcam = None if args.no_dashcam or not DASHCAM.is_dir() else decode_dashcam(out / "dashcam")
    results: dict = {"machine": f"{platform.processor() or platform.machine()}, torch {torch.__version__}, "
                                f"{torch.get_num_threads()} threads",
                     "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "mirror": args.mirror,
                     "fit": args.fit,
                     "models": {}}
    if not args.no_classical:
        from xvo.model.frames import centre_crop

        frames, gt, K = kitti07()
        crop, Kc = centre_crop(frames, CROP, K)
        results["classical"] = {"kitti07": classical(frames, K, gt), "kitti07-crop": classical(crop, Kc, gt)}
    def load(path: str):
        model = load_model(path).eval()
        if args.fit:
            model.config = dataclasses.replace(model.config, input_fit=args.fit)
        return model

    for name, path in models:
        t = time.perf_counter()
        model = load(path)
        results["models"][name] = {"checkpoint": str(path), **evaluate(model, args.mirror, dashcam)}
        print(f"[{name}] evaluated in {time.perf_counter() - t:.0f} s", flush=True)
    if args.ensemble and len(args.model) > 1:
        members = [load(m) for m in args.model]
        results["models"]["ensemble"] = {"checkpoint": list(args.model), **evaluate(members, args.mirror, dashcam)}
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    (out / "results.md").write_text(markdown(results) + "\n")
    plot_speeds(results, out / "speeds.png")
    plot_paths(results, out / "paths.png")
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
