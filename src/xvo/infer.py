"""Run a trained model over a frame sequence: metric trajectory plus per-frame uncertainty.

The network sees pairs (frame i, frame i+1) and predicts T_rel with a matrix-Fisher
distribution over its rotation; the trajectory is T_i = T_{i-1} @ T_rel, starting at the
identity. Frames stream through in batches, so a long video needs little memory.

>>> from xvo.model import XVO, model_config
>>> import numpy as np
>>> net = XVO(model_config("small")).eval()
>>> frames = [np.full((40, 60, 3), v, np.uint8) for v in (10, 20, 30)]
>>> pred = predict_frames(net, frames)
>>> pred.poses.shape, pred.entropy.shape
((3, 4, 4), (2,))
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .fileio import atomic_path
from .geometry import integrate_relative, rebase
from .layout import IMAGE_EXTS, read_image, read_sequence
from .trajectory import write_kitti, write_tum


@dataclass
class TrajectoryPrediction:
    """Prediction over N frames (N - 1 pairs)."""

    poses: np.ndarray
    """(N, 4, 4) camera-to-world, the first frame is the identity."""
    relative: np.ndarray
    """(N-1, 4, 4) predicted T_rel of each pair."""
    fisher: np.ndarray
    """(N-1, 3, 3) matrix-Fisher parameter of each pair's rotation."""
    entropy: np.ndarray
    """(N-1,) nats (0 = uniform on SO(3); lower = more confident)."""
    spread: np.ndarray
    """(N-1, 3) per-axis angular spread in degrees."""
    times: np.ndarray | None = None
    """(N,) seconds, where the source has them."""

    def __len__(self) -> int:
        return len(self.poses)


def _pairs(frames: Iterable[np.ndarray]) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    prev = None
    for f in frames:
        if prev is not None:
            yield prev, f
        prev = f


def predict_frames(model, frames: Iterable[np.ndarray], batch_size: int = 8, progress: bool = False,
                   total: int | None = None, times: np.ndarray | None = None) -> TrajectoryPrediction:
    """Predict the trajectory of a stream of uint8 (H, W, 3) RGB frames of one size."""
    from tqdm import tqdm

    rel, fisher, entropy, spread = [], [], [], []
    batch: list[tuple[np.ndarray, np.ndarray]] = []
    bar = tqdm(total=None if total is None else max(total - 1, 0), unit="pair", disable=not progress,
               desc="predict")

    def flush() -> None:
        p = model.predict_pairs([a for a, _ in batch], [b for _, b in batch], batch_size=len(batch))
        rel.append(p.pose)
        fisher.append(p.fisher)
        entropy.append(p.entropy)
        spread.append(p.spread)
        bar.update(len(batch))
        batch.clear()

    for pair in _pairs(frames):
        batch.append(pair)
        if len(batch) == batch_size:
            flush()
    if batch:
        flush()
    bar.close()
    if not rel:
        raise InputError("need at least two frames to predict a motion")
    R = np.concatenate(rel)
    return TrajectoryPrediction(integrate_relative(R), R, np.concatenate(fisher), np.concatenate(entropy),
                                np.concatenate(spread), times)


def image_folder_frames(folder: str | Path) -> list[Path]:
    """Image files of a folder in name order (PNG / JPEG)."""
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if len(files) < 2:
        raise InputError(f"found {len(files)} image(s) (PNG or JPEG); need at least two", folder)
    return files


def read_frames(files: Iterable[Path]) -> Iterator[np.ndarray]:
    """Decode image files one at a time; every frame must have the first one's size."""
    shape = None
    for f in files:
        img = read_image(f)
        if shape is None:
            shape = img.shape
        elif img.shape != shape:
            raise InputError(f"frame size {img.shape[1]}x{img.shape[0]} differs from the first frame's "
                             f"{shape[1]}x{shape[0]}", f)
        yield img


def sequence_frames(root: str | Path, seq: str) -> tuple[list[Path], np.ndarray]:
    """Frame files and times (s) of sequence ``seq`` of a dataset in the common layout (validated)."""
    info = read_sequence(root, seq)
    return [info.frame_path(i) for i in range(info.num_frames)], info.times


def predict_sequence(model, root: str | Path, seq: str, batch_size: int = 8, progress: bool = False) -> TrajectoryPrediction:
    """Predict sequence ``seq`` of a dataset in the common layout."""
    files, times = sequence_frames(root, seq)
    return predict_frames(model, read_frames(files), batch_size, progress, total=len(files), times=times)


def write_prediction(pred: TrajectoryPrediction, out_dir: str | Path, name: str = "trajectory",
                     gt: np.ndarray | None = None, plot: bool = True) -> dict[str, Path]:
    """Write ``<name>.txt`` (KITTI), ``<name>.tum`` (TUM), ``<name>_uncertainty.csv`` and a plot."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"kitti": out / f"{name}.txt", "tum": out / f"{name}.tum", "uncertainty": out / f"{name}_uncertainty.csv"}
    times = pred.times if pred.times is not None else np.arange(len(pred)) * 0.1
    write_kitti(paths["kitti"], pred.poses)
    write_tum(paths["tum"], times, pred.poses)
    step = np.linalg.norm(pred.relative[:, :3, 3], axis=1)
    rows = ["pair,frame_from,frame_to,time,step_m,entropy,spread_x_deg,spread_y_deg,spread_z_deg"]
    for k in range(len(pred.relative)):
        sx, sy, sz = pred.spread[k]
        rows.append(f"{k},{k},{k + 1},{times[k + 1]:.6f},{step[k]:.6f},{pred.entropy[k]:.6f},{sx:.6f},{sy:.6f},{sz:.6f}")
    with atomic_path(paths["uncertainty"]) as tmp:
        tmp.write_text("\n".join(rows) + "\n")
    if plot:
        paths["plot"] = out / f"{name}.png"
        plot_prediction(pred, paths["plot"], gt=gt, title=name)
    return paths


def plot_prediction(pred: TrajectoryPrediction, path: str | Path, gt: np.ndarray | None = None, title: str = "") -> None:
    """Top-down path coloured by entropy, and entropy and step length against frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1.2, 1]})
    ax = axes[0]
    p = pred.poses[:, :3, 3]
    if gt is not None:
        g = rebase(gt)[:, :3, 3]  # the prediction starts at the identity
        ax.plot(g[:, 0], g[:, 2], "k--", lw=1.2, label="ground truth")
    ax.plot(p[:, 0], p[:, 2], color="0.6", lw=0.8)
    sc = ax.scatter(p[1:, 0], p[1:, 2], c=pred.entropy, s=8, cmap="viridis_r", label="prediction")
    fig.colorbar(sc, ax=ax, label="rotation entropy (nats)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best")
    ax.set_title(title or "trajectory")
    ax2 = axes[1]
    k = np.arange(1, len(pred))
    ax2.plot(k, pred.entropy, label="entropy (nats)")
    ax2.set_xlabel("frame")
    ax2.set_ylabel("entropy (nats)")
    ax3 = ax2.twinx()
    ax3.plot(k, np.linalg.norm(pred.relative[:, :3, 3], axis=1), color="tab:orange", lw=0.8)
    ax3.set_ylabel("step length (m)", color="tab:orange")
    ax2.set_title("uncertainty and speed")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
