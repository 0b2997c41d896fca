"""Does the dashcams' slow reading come from DIS losing large motions over a 10 fps frame gap?

    .venv/bin/python benchmarks/dashcam_frame_gap.py [--model FILE] [--frames 450]
    .venv/bin/python benchmarks/dashcam_frame_gap.py --kitti07 [--model FILE]

The dashcam videos run at 25-30 fps; ``xvo run`` reads pairs 0.1 s apart. At highway speed the
road moves tens of pixels in that time, which DIS's coarse-to-fine search can lose. This reads
each video's first ``--frames`` frames at its own rate and gives the model (default: the shipped
one) every 0.1 s pair twice: with DIS's flow of the pair as it is, and with the flow chained
over the video's own frames in between (DIS between consecutive frames, each step's flow
sampled where the previous steps carried the pixel, then summed), so each DIS call sees a
third of the motion. It prints the median speed read, its 10th-90th percentiles and the
largest jump between consecutive pairs, both ways.

``--kitti07`` runs the same comparison where the truth is known instead: real KITTI 07 frames
0-159 read every ``k``-th frame (k = 1-4: the same road driven k times as fast, up to 23 m/s),
the scale (summed predicted step lengths over true) with DIS's flow of each k-frame pair and with
the flow chained over the frames in between, and how much of the chained flow's lower half
(mostly road) DIS's direct flow reads (the ratio of their median magnitudes). Each pair is read
once (no test-time mirror).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DASHCAM = REPO.parent / "shared" / "data" / "real" / "dashcam"


def chained_flow(grey: np.ndarray, dis) -> np.ndarray:
    """(K + 1, H, W) uint8 grey frames -> (H, W, 2) flow from the first to the last, chained."""
    import cv2

    h, w = grey.shape[1:]
    total = np.zeros((h, w, 2), np.float32)
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    for k in range(len(grey) - 1):
        step = dis.calc(grey[k], grey[k + 1], None)
        total += cv2.remap(step, gx + total[..., 0], gy + total[..., 1], cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
    return total


def kitti07_gaps(net, dis, gaps: tuple[int, ...] = (1, 2, 3, 4)) -> None:
    """Print, for KITTI 07 read every k-th frame: the scale with direct and chained flow, and DIS's share."""
    import torch

    sys.path.insert(0, str(REPO / "benchmarks"))
    import real

    from xvo.geometry import relative_poses

    frames, gt, _ = real.kitti07()
    x = net.prepare_frames(np.stack(frames))
    weights = torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    grey = (x * weights).sum(1).mul(255).round().clamp(0, 255).byte().numpy()
    print("| frame gap | mean true step (m) | scale, DIS's flow | scale, chained flow | DIS / chained, lower half |")
    print("|---|---|---|---|---|")
    for k in gaps:
        starts = list(range(0, len(frames) - k, k))
        true = np.linalg.norm(relative_poses(gt[::k][: len(starts) + 1])[:, :3, 3], axis=1)
        pairs = torch.cat((x[starts], x[[i + k for i in starts]]), 1)
        chained = np.stack([chained_flow(grey[i : i + k + 1], dis) for i in starts])
        direct = np.stack([dis.calc(grey[i], grey[i + k], None) for i in starts])
        low = slice(grey.shape[1] // 2, None)
        share = np.median(np.linalg.norm(direct[:, low], axis=-1)) / np.median(np.linalg.norm(chained[:, low], axis=-1))
        scale = []
        with torch.no_grad():
            for flow in (None, torch.from_numpy(chained).permute(0, 3, 1, 2)):
                t = torch.cat([net(pairs[b : b + 16], aux=False, **({} if flow is None else {"flow": flow[b : b + 16]}))
                               .translation for b in range(0, len(pairs), 16)])
                scale.append(float(t.norm(dim=1).sum()) / true.sum())
        print(f"| {k} | {true.mean():.2f} | {scale[0]:.2f} | {scale[1]:.2f} | {share:.2f} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    ap.add_argument("--frames", type=int, default=450, help="frames read from the start of each video")
    ap.add_argument("--kitti07", action="store_true", help="KITTI 07 read every 1st-4th frame instead")
    args = ap.parse_args(argv)
    if args.kitti07:
        import cv2

        from xvo.model import load_model

        net = load_model(args.model).eval()
        if net.config.cnn.input != "flow":
            print("the model must read optical flow (cnn.input: flow)", file=sys.stderr)
            return 2
        kitti07_gaps(net, cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM))
        return 0
    if not DASHCAM.is_dir():
        print(f"{DASHCAM} is needed", file=sys.stderr)
        return 2
    import av
    import cv2
    import torch

    from xvo.model import load_model

    net = load_model(args.model).eval()
    if net.config.cnn.input != "flow":
        print("the model must read optical flow (cnn.input: flow)", file=sys.stderr)
        return 2
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)  # as xvo.model.dis
    weights = torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    print("| video | fps | pairs | direct: median (p10-p90), largest jump | chained: median (p10-p90), largest jump |")
    print("|---|---|---|---|---|")
    for video in sorted(DASHCAM.glob("*.mp4")):
        with av.open(str(video)) as c:
            fps = float(c.streams.video[0].average_rate)
            frames = [f.to_ndarray(format="rgb24") for _, f in zip(range(args.frames), c.decode(video=0), strict=False)]
        gap = max(1, round(fps / 10))
        x = net.prepare_frames(np.stack(frames))
        grey = (x * weights).sum(1).mul(255).round().clamp(0, 255).byte().numpy()
        starts = list(range(0, len(frames) - gap, gap))
        pairs = torch.cat((x[starts], x[[i + gap for i in starts]]), 1)
        chained = torch.from_numpy(np.stack([chained_flow(grey[i : i + gap + 1], dis) for i in starts]))
        cells = []
        with torch.no_grad():
            for flow in (None, chained.permute(0, 3, 1, 2)):
                out = net(pairs, aux=False) if flow is None else net(pairs, aux=False, flow=flow)
                speed = np.linalg.norm(out.translation.numpy(), axis=1) * fps / gap
                cells.append(f"{np.median(speed):.1f} ({np.percentile(speed, 10):.1f}-{np.percentile(speed, 90):.1f}), "
                             f"{np.abs(np.diff(speed)).max():.1f}")
        print(f"| {video.stem} | {fps:.0f} | {len(starts)} | {cells[0]} | {cells[1]} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
