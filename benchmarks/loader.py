"""Training-loader throughput: pairs per second at 384 x 640 with augmentation and audio.

Builds a dataset in the common layout (frames from the real dashcam clip when ../shared/data is
there, else textured synthetic frames; 960 x 540 JPEG, stereo 44.1 kHz audio, optionally
mask/flow/depth PNG labels shaped like real ones), then times ``make_loader(SequenceDataset(...), workers=2)`` and, as
the peer, the loader people usually write first: PIL decode + crop + resize per frame and the
whole WAV read per item, in a default DataLoader.

    .venv/bin/python benchmarks/loader.py [--frames 200] [--batches 40] [--workers 2] [--repeat 3] [--labels]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from xvo import layout
from xvo.data import AugmentConfig, SequenceDataset, make_loader
from xvo.data.ingest import IngestOptions, ingest_video

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO.parent / "shared" / "data" / "real" / "dashcam" / "solidWhiteRight.mp4"


def build(root: Path, frames: int, labels: bool) -> str:
    if CLIP.is_file():
        ingest_video(CLIP, root, "dash", IngestOptions(fps=25, max_side=None))
        info = layout.read_sequence(root, "dash")
        n = info.num_frames
    else:
        rng = np.random.default_rng(0)
        sp = layout.SequencePaths(root, "dash")
        base = rng.integers(0, 255, (540 // 8, 960 // 8, 3), dtype=np.uint8)
        import cv2

        for i in range(frames):
            img = cv2.resize(np.roll(base, i, 1), (960, 540), interpolation=cv2.INTER_CUBIC)
            layout.write_image(sp.image_dir / layout.frame_name(i, ".jpg"), img)
        n = frames
        layout.write_times(sp.times, np.arange(n) / 25)
        t = np.arange(int((n / 25 + 0.1) * 44100)) / 44100
        layout.write_audio(sp.audio, 0.3 * np.stack([np.sin(2 * np.pi * 300 * t), np.sin(2 * np.pi * 200 * t)], 1))
    sp = layout.SequencePaths(root, "dash")
    if labels:
        # label maps shaped like real ones (PNG cost depends on content): a ground-plane depth,
        # an expanding flow field, two vehicle blobs
        yy, xx = np.mgrid[0:540, 0:960].astype(np.float64)
        d = np.where(yy > 280, 1.65 * 700 / np.maximum(yy - 270, 1), 80.0) + 0.01 * xx
        f = np.stack([(xx - 480) * 0.02, (yy - 270) * 0.02], -1)
        m = np.zeros((540, 960), np.uint8)
        m[300:400, 100:300] = 1
        m[280:330, 600:680] = 1
        for i in range(n):
            layout.write_mask(sp.mask_dir / layout.frame_name(i), m)
            layout.write_depth(sp.depth_dir / layout.frame_name(i), d)
            if i < n - 1:
                layout.write_flow(sp.flow_dir / layout.frame_name(i), f)
    return "dash"


class NaivePairs(torch.utils.data.Dataset):
    """The peer: PIL + per-item WAV read, same crop/resize semantics for the images and audio."""

    def __init__(self, root: Path, seq: str, size=(384, 640), audio_len=4410):
        self.info = layout.read_sequence(root, seq)
        self.size, self.audio_len = size, audio_len

    def __len__(self) -> int:
        return self.info.num_frames - 1

    def __getitem__(self, i: int):
        from PIL import Image
        from scipy.io import wavfile

        rng = np.random.default_rng(i)
        k = rng.uniform(0.7, 1.0) if rng.random() < 0.7 else 1.0
        out = {}
        for key, j in (("img1", i), ("img2", i + 1)):
            im = Image.open(self.info.frame_path(j)).convert("RGB")
            W, H = im.size
            cw, ch = int(k * W), int(k * H)
            im = im.crop((0, 0, cw, ch)).resize((self.size[1], self.size[0]), Image.BILINEAR)
            out[key] = torch.from_numpy(np.asarray(im).copy()).permute(2, 0, 1).float() / 255
        rate, wav = wavfile.read(self.info.paths.audio)
        a, b = layout.audio_window(self.info.times, i)
        seg = wav[a:b].astype(np.float32) / 32768
        x = np.linspace(0, len(seg) - 1, self.audio_len)
        out["audio"] = torch.from_numpy(np.stack([np.interp(x, np.arange(len(seg)), seg[:, c]) for c in range(2)]).astype(np.float32))
        return out


def time_loader(loader, batches: int, batch_size: int) -> float:
    it = iter(loader)
    for _ in range(2):  # warm-up: worker start, first files
        next(it)
    t = time.perf_counter()
    done = 0
    while done < batches:
        try:
            next(it)
        except StopIteration:
            it = iter(loader)
            continue
        done += 1
    return batches * batch_size / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200, help="synthetic frames when the real clip is absent")
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each loader; the median is reported")
    ap.add_argument("--labels", action="store_true", help="also load mask, flow and depth PNG labels")
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        seq = build(root, args.frames, args.labels)
        labels = ("mask", "flow", "depth") if args.labels else ()
        ds = SequenceDataset(root, [seq], size=(384, 640), augment=AugmentConfig(flip_prob=0.5), audio_len=4410, labels=labels)
        ds[0]  # warm-up: opens the audio map
        t = time.perf_counter()
        for k in range(40):
            ds[k % len(ds)]
        per_item = (time.perf_counter() - t) / 40
        ds8 = SequenceDataset(root, [seq], size=(384, 640), augment=AugmentConfig(flip_prob=0.5), audio_len=4410,
                              labels=labels, uint8_images=True)
        ours, ours8, peer = [], [], []
        for _ in range(args.repeat):  # alternate, so all see the same machine load
            ours.append(time_loader(make_loader(ds, args.batch_size, workers=args.workers), args.batches, args.batch_size))
            ours8.append(time_loader(make_loader(ds8, args.batch_size, workers=args.workers), args.batches, args.batch_size))
            peer.append(time_loader(torch.utils.data.DataLoader(NaivePairs(root, seq), batch_size=args.batch_size,
                                                                shuffle=True, num_workers=args.workers),
                                    args.batches, args.batch_size))
        ours, ours8, peer = (float(np.median(v)) for v in (ours, ours8, peer))
        src = "real dashcam frames 960x540 JPEG" if CLIP.is_file() else "synthetic 960x540 JPEG"
        print(f"source: {src}; {len(ds)} pairs; labels: {', '.join(labels) or 'none'}; audio L=4410")
        print(f"xvo SequenceDataset, 1 process: {1 / per_item:.1f} pairs/s ({per_item * 1e3:.1f} ms/pair)")
        print(f"xvo make_loader, {args.workers} workers, batch {args.batch_size}: {ours:.1f} pairs/s (median of {args.repeat})")
        print(f"xvo make_loader, uint8_images=True: {ours8:.1f} pairs/s")
        print(f"peer (PIL + per-item WAV read, default DataLoader), {args.workers} workers: {peer:.1f} pairs/s")


if __name__ == "__main__":
    main()
