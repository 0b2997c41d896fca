"""How much of the true motion DIS optical flow reads on rendered frames (the synthetic world).

    .venv/bin/python benchmarks/dis_fidelity.py out/bench-learning/data/train [--pairs 48]
    .venv/bin/python benchmarks/dis_fidelity.py out/bench-learning/data/train-texture --jpeg 10 50

The ``flow-cnn`` network reads DIS's flow; it is trained on the synthetic world and used on real
video. Where DIS reads the synthetic world worse than real frames (flat-coloured surfaces give its
patch search nothing to hold), the network learns a gain that real frames do not need, and reads
real motion too fast. This probe measures that gain against the renderer's exact flow, at the
network's input size (96 x 320, grey, as ``xvo.model.peer.flow_input`` computes it):

- ``along``: the median over pixels of (DIS . exact) / |exact|^2, the share of the true motion that
  DIS reads along its direction (1 = all of it);
- ``magnitude``: the median of |DIS| / |exact|;
- both for the whole frame and for its lower half (mostly road: where speed is read), over pixels
  whose exact flow is at least 0.5 px.

``--jpeg LO HI`` re-encodes both frames of each pair as JPEG at a quality drawn in [LO, HI] after
the resize: does compression, which wipes out the fine texture of real dashcam roads, make DIS
read less of the synthetic motion? (Measured: no, not at qualities a video would use;
docs/benchmarks.md, "Real frames".)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

SIZE = (96, 320)  # the flow-cnn input (H, W)
MIN_FLOW = 0.5  # px at SIZE: below it the ratio is noise


def jpeg_roundtrip(img: np.ndarray, quality: int) -> np.ndarray:
    """A uint8 RGB image encoded as JPEG at ``quality`` and decoded again (through BGR: standard luma)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"JPEG encoding of a {img.shape} image failed")
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def pair_ratios(img1: np.ndarray, img2: np.ndarray, flow: np.ndarray, valid: np.ndarray,
                quality: int = 0) -> dict[str, np.ndarray]:
    """Per-pixel ratios of DIS's flow to the exact ``flow`` (H0, W0, 2) of one RGB pair, at SIZE
    (``quality``: both frames JPEG-encoded at it after the resize; 0: not)."""
    import cv2

    from xvo.model.dis import dis_flow, rgb_to_grey

    h, w = SIZE
    sy, sx = h / img1.shape[0], w / img1.shape[1]
    small = [cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in (img1, img2)]
    if quality:
        small = [jpeg_roundtrip(im, quality) for im in small]
    grey = rgb_to_grey(np.stack(small))
    dis = dis_flow(grey[:1], grey[1:])[0]
    exact = cv2.resize(flow, (w, h), interpolation=cv2.INTER_NEAREST) * np.array([sx, sy], np.float32)
    ok = cv2.resize(valid.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
    n2 = (exact ** 2).sum(-1)
    ok &= n2 >= MIN_FLOW ** 2
    along = (dis * exact).sum(-1) / np.maximum(n2, 1e-12)
    mag = np.linalg.norm(dis, axis=-1) / np.sqrt(np.maximum(n2, 1e-12))
    lower = np.zeros_like(ok)
    lower[h // 2 :] = True
    return {"along": along[ok], "magnitude": mag[ok], "along_lower": along[ok & lower],
            "magnitude_lower": mag[ok & lower]}


def measure(root: Path, pairs: int, seed: int = 0, jpeg: tuple[int, int] | None = None) -> dict[str, float]:
    """Median ratios over ``pairs`` random pairs of the sequences under ``root`` that have flow."""
    from xvo.layout import SequencePaths, frame_name, list_sequences, read_flow, read_image

    rng = np.random.default_rng(seed)
    seqs = [s for s in list_sequences(root) if SequencePaths(root, s).flow_dir.is_dir()]
    if not seqs:
        raise SystemExit(f"{root}: no sequence with flow labels (render it with flow)")
    acc: dict[str, list] = {}
    for k in range(pairs):
        paths = SequencePaths(root, seqs[rng.integers(len(seqs))])
        n = len(sorted(paths.flow_dir.glob("*.png")))
        i = int(rng.integers(0, max(n - 1, 1)))
        img1, img2 = read_image(paths.image_dir / frame_name(i)), read_image(paths.image_dir / frame_name(i + 1))
        flow, valid = read_flow(paths.flow_dir / frame_name(i))
        quality = int(rng.integers(jpeg[0], jpeg[1] + 1)) if jpeg else 0
        for key, v in pair_ratios(img1, img2, flow, valid, quality).items():
            acc.setdefault(key, []).append(v)
        print(f"\rpairs {k + 1}/{pairs}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    return {key: float(np.median(np.concatenate(v))) for key, v in acc.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", help="a dataset root in the common layout, rendered with flow")
    ap.add_argument("--pairs", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jpeg", type=int, nargs=2, metavar=("LO", "HI"), help="JPEG quality range of both frames")
    args = ap.parse_args(argv)
    figures = measure(Path(args.root), args.pairs, args.seed, tuple(args.jpeg) if args.jpeg else None)
    print(json.dumps({"root": args.root, "pairs": args.pairs, "jpeg": args.jpeg,
                      **{k: round(v, 3) for k, v in figures.items()}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
