"""Example frames of every ``xvo synth`` preset for docs/synth.md (docs/images/synth/).

    .venv/bin/python benchmarks/synth_gallery.py [--out docs/images/synth] [--scale 0.25]

For each preset it generates a short sequence with the CLI's own code path, reads the written
files back through :mod:`xvo.layout` and saves small PNGs: the RGB frame, the depth (turbo
colour map, log scale), the forward flow (Middlebury-style colour wheel) and the mask over a
dimmed frame (vehicles orange, pedestrians cyan).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from xvo.layout import read_depth, read_flow, read_image, read_mask
from xvo.synth import generate_sequence

EXAMPLES = {  # preset: (seed, frame, time of day, weather): chosen to show the variety
    "kitti": (4, 30, None, None),
    "nuscenes": (7, 30, "night", None),
    "argoverse2": (3, 30, "dusk", None),
    "youtube": (5, 30, None, "rain"),
}


def depth_vis(depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    d = np.log(np.clip(depth, 1.0, 250.0)) / np.log(250.0)
    col = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_TURBO)[:, :, ::-1]
    col[~valid] = 0
    return col


def flow_vis(flow: np.ndarray, valid: np.ndarray) -> np.ndarray:
    mag = np.linalg.norm(flow, axis=-1)
    ang = np.arctan2(-flow[..., 1], -flow[..., 0])
    hsv = np.zeros(flow.shape[:2] + (3,), np.uint8)
    hsv[..., 0] = ((ang + np.pi) / (2 * np.pi) * 179).astype(np.uint8)
    top = max(float(np.percentile(mag[valid], 99)), 1e-6) if valid.any() else 1.0
    hsv[..., 1] = np.clip(np.sqrt(mag / top) * 255, 0, 255).astype(np.uint8)
    hsv[..., 2] = 255
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    rgb[~valid] = 0
    return rgb


def mask_vis(img: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = (img * 0.35).astype(np.uint8)
    out[mask == 1] = (255, 140, 0)
    out[mask == 2] = (0, 220, 255)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "images" / "synth")
    ap.add_argument("--scale", type=float, default=0.25)
    ap.add_argument("--width", type=int, default=400, help="saved image width (px)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for preset, (seed, frame, tod, weather) in EXAMPLES.items():
        with tempfile.TemporaryDirectory() as d:
            generate_sequence(preset, frame + 2, args.scale, seed, d, "00", time_of_day=tod, weather=weather,
                              audio=False)
            seq = Path(d) / "sequences" / "00"
            name = f"{frame:06d}.png"
            img = read_image(seq / "image_2" / name)
            depth, dv = read_depth(seq / "depth" / name)
            flow, fv = read_flow(seq / "flow" / name)
            mask = read_mask(seq / "mask" / name)
        h = int(round(img.shape[0] * args.width / img.shape[1]))
        for kind, pic in (("rgb", img), ("depth", depth_vis(depth, dv)), ("flow", flow_vis(flow, fv)),
                          ("mask", mask_vis(img, mask))):
            interp = cv2.INTER_AREA if kind == "rgb" else cv2.INTER_NEAREST
            small = cv2.resize(pic, (args.width, h), interpolation=interp)
            path = args.out / f"{preset}_{kind}.png"
            cv2.imwrite(str(path), small[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
            print(path, path.stat().st_size // 1024, "KiB")


if __name__ == "__main__":
    main()
