"""Auxiliary labellers (``xvo label --aux``) against the synthetic world's exact labels, and
their speed on this machine.

Renders one synthetic sequence with exact float labels (``xvo synth --exact``), runs every
labeller on it one frame (pair) at a time and reports, per labeller, frames per second (the
labeller's call only, after one warm-up call) and its error:

- flow: end-point error (pixels) against the exact flow, at the frame size and at the label size
  (both resampled by the rules of ``xvo.train.label.dense``), beside the error of a zero flow;
- seg: IoU of the dynamic-object pixels (vehicle or pedestrian) against the exact mask;
- depth: AbsRel against the exact depth, raw and after median scaling (GLPDepth NYU is metric
  indoors only).

A labeller whose weights are not found (``--weights-dir``, then torchvision's cache) runs on a
weights file saved from a randomly initialised network: its speed is real, its error only shows
the plumbing. Needs torchvision for RAFT and Mask R-CNN (those rows are skipped without it).

``--dashcam CLIP --plot FILE`` also ingests a video (10 fps, max side 640), labels its flow with
DIS at the ``paper`` decoder size and draws one labelled pair.

    python benchmarks/labellers.py [--frames 8] [--scale 0.25] [--label-size 96x160]
        [--weights-dir DIR] [--dashcam CLIP --plot FILE]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _time(fn, n: int) -> tuple[list, float]:
    fn(0)  # warm-up
    t = time.perf_counter()
    outs = [fn(k) for k in range(n)]
    return outs, n / (time.perf_counter() - t)


def _weights(name: str, weights_dir: Path | None, build, tmp: Path) -> tuple[Path, str]:
    """A real weights file (weights_dir, then torchvision's cache) or one of a random network."""
    from xvo.train.label.weights import hub_cache_dir

    for d in ([weights_dir] if weights_dir else []) + [hub_cache_dir()]:
        if (d / name).is_file():
            return d / name, "real"
    torch.manual_seed(0)
    path = tmp / name
    torch.save(build().state_dict(), path)
    return path, "random"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--scale", type=float, default=0.25, help="synthetic frame scale (0.25: 310 x 94)")
    ap.add_argument("--label-size", default="96x160")
    ap.add_argument("--weights-dir", type=Path)
    ap.add_argument("--glpdepth", type=Path, help="GLPDepth NYU weights (default: a random network)")
    ap.add_argument("--skip", default="", help="comma-separated labellers to leave out")
    ap.add_argument("--dashcam", type=Path)
    ap.add_argument("--plot", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))

    from xvo.layout import read_image, read_mask
    from xvo.synth.generate import generate_sequence
    from xvo.train.label.dense import parse_size, resize_depth, resize_flow
    from xvo.train.label.labellers import DISFlow

    size = parse_size(args.label_size)
    skip = set(filter(None, args.skip.split(",")))
    tmp = Path(tempfile.mkdtemp(prefix="xvo-labellers-"))
    t0 = time.perf_counter()
    seq = generate_sequence("kitti", args.frames + 1, scale=args.scale, seed=3, out_root=tmp / "syn", exact=True,
                            audio=False)
    print(f"synthetic sequence: {args.frames + 1} frames in {time.perf_counter() - t0:.0f} s")
    frames = np.stack([read_image(seq / "image_2" / f"{k:06d}.png") for k in range(args.frames + 1)])
    H, W = frames.shape[1:3]
    n = args.frames
    print(f"frames {H} x {W}, label size {size}, torch threads {torch.get_num_threads()}")
    rows = []

    gt_flow = [np.load(seq / "flow" / f"{k:06d}.npy") for k in range(n)]
    labellers = {"dis": lambda: (DISFlow(), "-"), "dis-fast": lambda: (DISFlow(preset="fast"), "-")}
    try:
        import torchvision  # noqa: F401
        from torchvision.models.detection import (
            MaskRCNN_ResNet50_FPN_Weights,
            maskrcnn_resnet50_fpn,
        )
        from torchvision.models.optical_flow import (
            Raft_Large_Weights,
            Raft_Small_Weights,
            raft_large,
            raft_small,
        )

        from xvo.train.label.vision import MaskRCNNSeg, RAFTFlow

        def raft(small: bool):
            url = (Raft_Small_Weights.C_T_V2 if small else Raft_Large_Weights.C_T_SKHT_V2).url
            path, kind = _weights(Path(url).name, args.weights_dir, lambda: (raft_small if small else raft_large)(weights=None), tmp)
            return RAFTFlow.load(small=small, weights=path), kind

        labellers["raft-small"] = lambda: raft(True)
        labellers["raft"] = lambda: raft(False)
        have_tv = True
    except Exception as e:
        print(f"torchvision not usable ({type(e).__name__}): RAFT and Mask R-CNN left out")
        have_tv = False

    for name, make in labellers.items():
        if name in skip:
            continue
        lab, kind = make()
        outs, fps = _time(lambda k, lab=lab: lab.flow(frames[k : k + 1], frames[k + 1 : k + 2]), n)
        full, small, zero_s, zero_f = [], [], [], []
        for k, (f, v) in enumerate(outs):
            g = gt_flow[k]
            gv = np.isfinite(g).all(-1)
            ok = gv & v[0]
            full.append(np.linalg.norm(f[0] - g, axis=-1)[ok].mean())
            zero_f.append(np.linalg.norm(np.nan_to_num(g), axis=-1)[ok].mean())
            fs, vs = resize_flow(f[0], v[0], size)
            gs, gvs = resize_flow(np.nan_to_num(g), gv, size)
            oks = vs & gvs
            small.append(np.linalg.norm(fs - gs, axis=-1)[oks].mean())
            zero_s.append(np.linalg.norm(gs, axis=-1)[oks].mean())
        rows.append((f"flow {name}", kind, fps, f"EPE {np.mean(full):.2f} px (zero flow {np.mean(zero_f):.2f}) at "
                     f"{H}x{W}; {np.mean(small):.3f} (zero {np.mean(zero_s):.3f}) at {size[0]}x{size[1]}"))
        print(rows[-1])

    if have_tv and "maskrcnn" not in skip:
        url = MaskRCNN_ResNet50_FPN_Weights.COCO_V1.url
        path, kind = _weights(Path(url).name, args.weights_dir,
                              lambda: maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=91), tmp)
        seg = MaskRCNNSeg.load(weights=path)
        outs, fps = _time(lambda k: seg.masks(frames[k : k + 1]), n)
        inter = union = 0
        for k, m in enumerate(outs):
            gt = read_mask(seq / "mask" / f"{k:06d}.png")
            known = gt != 255
            a, b = (m[0] > 0) & known, (gt > 0) & (gt != 255)
            inter += int((a & b).sum())
            union += int((a | b).sum())
        rows.append(("seg maskrcnn", kind, fps, f"dynamic-object IoU {inter / max(union, 1):.3f} "
                     f"({union} union pixels in {n} frames)"))
        print(rows[-1])

    if "glpdepth" not in skip:
        from xvo.train.label.glpdepth import GLPDepth, GLPDepthLabeller

        path, kind = args.glpdepth, "real"
        if path is None:
            torch.manual_seed(0)
            path, kind = tmp / "glpdepth.pth", "random"
            torch.save(GLPDepth().state_dict(), path)
        gl = GLPDepthLabeller.load(path)
        gl.work_size = (max(32, H // 32 * 32), max(32, W // 32 * 32))
        outs, fps = _time(lambda k: gl.depth(frames[k : k + 1]), n)
        raw, scaled = [], []
        for k, (d, v) in enumerate(outs):
            g = np.load(seq / "depth" / f"{k:06d}.npy")
            ok = v[0] & np.isfinite(g) & (g > 0) & (g < 80)
            ds, _ = resize_depth(d[0], v[0], None)
            raw.append(np.mean(np.abs(ds[ok] - g[ok]) / g[ok]))
            s = np.median(g[ok]) / np.median(ds[ok])
            scaled.append(np.mean(np.abs(s * ds[ok] - g[ok]) / g[ok]))
        rows.append(("depth glpdepth", kind, fps, f"AbsRel {np.mean(raw):.3f}, median-scaled {np.mean(scaled):.3f} "
                     f"(work size {gl.work_size[0]}x{gl.work_size[1]}, depth < 80 m)"))
        print(rows[-1])

    print("\n| labeller | weights | frames/s | error |\n|---|---|---|---|")
    for name, kind, fps, err in rows:
        print(f"| {name} | {kind} | {fps:.3g} | {err} |")

    if args.dashcam:
        from xvo.cli import main as xvo
        from xvo.eval.plots import plot_flow_label
        from xvo.layout import list_sequences, read_flow

        root = tmp / "dash"
        t = time.perf_counter()
        assert xvo(["ingest", str(args.dashcam), "--out", str(root), "--quiet"]) == 0
        t_ingest = time.perf_counter() - t
        t = time.perf_counter()
        assert xvo(["label", "--data", str(root), "--aux", "flow", "--quiet"]) == 0
        t_label = time.perf_counter() - t
        (name,) = list_sequences(root)
        d = root / "sequences" / name
        pairs = len(list((d / "flow").glob("*.png")))
        frames_n = len(list((d / "image_2").glob("*.jpg")))
        print(f"\ndashcam: ingest {t_ingest:.1f} s, label --aux flow {t_label:.1f} s ({pairs} flow files for "
              f"{frames_n} frames, {pairs / t_label:.1f} pairs/s including start-up)")
        if args.plot:
            k = pairs // 2
            f, v = read_flow(d / "flow" / f"{k:06d}.png")
            plot_flow_label(args.plot, read_image(d / "image_2" / f"{k:06d}.jpg"),
                            read_image(d / "image_2" / f"{k + 1:06d}.jpg"), f, v,
                            title=f"{args.dashcam.name}, pair {k}: DIS flow label at {f.shape[0]} x {f.shape[1]}")
            print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
