"""Run a trained model over a frame sequence: metric trajectory plus per-frame uncertainty.

The network sees pairs (frame i, frame i+1) and predicts T_rel with a matrix-Fisher
distribution over its rotation; the trajectory is T_i = T_{i-1} @ T_rel, starting at the
identity. Frames stream through in batches, so a long video needs little memory.

>>> from xvo.model import build_model, model_config
>>> import numpy as np
>>> net = build_model(model_config("small")).eval()
>>> frames = [np.full((40, 60, 3), v, np.uint8) for v in (10, 20, 30)]
>>> pred = predict_frames(net, frames)
>>> pred.poses.shape, pred.entropy.shape
((3, 4, 4), (2,))
"""

from __future__ import annotations

import fnmatch
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import InputError
from .fileio import atomic_path
from .geometry import integrate_relative
from .layout import IMAGE_EXTS, read_image, read_sequence, read_times
from .trajectory import write_kitti, write_tum

if TYPE_CHECKING:
    from .model import PoseNetwork

DEFAULT_FPS = 10.0
"""Frame rate assumed for an image folder without times.txt and without --fps."""



def _linalg_errors() -> tuple[type[Exception], ...]:
    """NumPy's and torch's linear-algebra errors (an SVD of NaN), importing torch only when asked."""
    import torch

    return np.linalg.LinAlgError, getattr(torch.linalg, "LinAlgError", RuntimeError)


def checked_prediction(predict, what: str, source: str | Path | None, model_name: str = "the model"):
    """``predict()``'s :class:`TrajectoryPrediction`, with non-finite outputs (NaN weights slip through
    as an overflow, or as a failed SVD of the Fisher parameters) an :class:`InputError` naming the
    checkpoint ``source``, ``what`` was predicted and the first bad pair, instead of a LinAlgError or
    a trajectory of NaN. ``predict`` may return (prediction, extra); the same shape is returned."""
    try:
        out = predict()
    except _linalg_errors() as e:
        raise InputError(f"{model_name} gives non-finite outputs on {what} ({type(e).__name__}); "
                         "check the checkpoint's weights", source) from None
    pred = out[0] if isinstance(out, tuple) else out
    k = len(pred.relative)
    checked = [("pose", pred.relative), ("fisher", pred.fisher), ("entropy", pred.entropy)]
    if pred.translation_sigma is not None:
        checked.append(("translation sigma", pred.translation_sigma))
    for key, arr in checked:
        bad = np.nonzero(~np.isfinite(np.asarray(arr).reshape(k, -1)).all(1))[0]
        if bad.size:
            raise InputError(f"{model_name} gives a non-finite {key} on {what}, pair {int(bad[0])} ({bad.size} of {k} "
                             "pairs); check the checkpoint's weights", source)
    return out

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
    translation_sigma: np.ndarray | None = None
    """(N-1,) metres: the std of each pair's translation error the model expects (None: a model
    without ``head.translation_sigma``)."""

    def __len__(self) -> int:
        return len(self.poses)


def predict_frames(model: PoseNetwork, frames: Iterable[np.ndarray], batch_size: int = 8, progress: bool = False,
                   total: int | None = None, times: np.ndarray | None = None,
                   precision: str = "auto", mirror: bool | None = None) -> TrajectoryPrediction:
    """Predict the trajectory of a stream of uint8 (H, W, 3) RGB frames of one size.

    Frames go through the network ``batch_size`` at a time (each frame's stage-1 features are
    computed once and shared by its two pairs: :class:`xvo.stream.PairStream`); ``precision``
    as :func:`xvo.model.runtime.resolve_precision` (``auto``: bf16 where the hardware computes it
    natively); ``mirror``: average each pair's prediction with
    that of the pair mirrored left-right (twice the cost; :class:`xvo.stream.PairStream`; None:
    the model's ``test_time_mirror``)."""
    from tqdm import tqdm

    from .stream import PairStream

    if batch_size < 1:  # 0 would never flush: the whole video would become one batch
        raise InputError(f"batch size must be at least 1, got {batch_size}")

    stream = PairStream(model, precision, mirror=mirror)
    rel, fisher, entropy, spread, sigma = [], [], [], [], []
    batch: list[np.ndarray] = []
    bar = tqdm(total=None if total is None else max(total - 1, 0), unit="pair", disable=not progress,
               desc="predict")

    def flush() -> None:
        p = stream.push(np.stack(batch))
        batch.clear()
        if p is None:
            return
        rel.append(p.pose)
        fisher.append(p.fisher)
        entropy.append(p.entropy)
        spread.append(p.spread)
        if p.translation_sigma is not None:
            sigma.append(p.translation_sigma)
        bar.update(len(p))

    with stream:
        for f in frames:
            f = np.asarray(f)
            if batch and f.shape != batch[0].shape:
                raise InputError(f"frame shape {f.shape} differs from the previous frame's {batch[0].shape}")
            batch.append(f)
            # batch_size pairs a push; the first push (no previous frame) takes one frame more
            if len(batch) == batch_size + (not stream.has_previous):
                flush()
        if batch:
            flush()
    bar.close()
    if not rel:
        raise InputError("need at least two frames to predict a motion")
    R = np.concatenate(rel)
    return TrajectoryPrediction(integrate_relative(R), R, np.concatenate(fisher), np.concatenate(entropy),
                                np.concatenate(spread), times, np.concatenate(sigma) if sigma else None)


def predict_live(model: PoseNetwork, frames: Iterable[np.ndarray], times: np.ndarray | None = None, progress: bool = False,
                 total: int | None = None, precision: str = "auto",
                 mirror: bool | None = None) -> tuple[TrajectoryPrediction, dict[str, float]]:
    """:func:`predict_frames` through :class:`xvo.stream.Odometry`, one frame at a time as a live
    camera would feed it; returns the prediction and the per-pair latency statistics (``pairs``,
    ``mean_s``, ``max_s``, ``last_s``). The poses are the odometry's running products."""
    from tqdm import tqdm

    from .stream import Odometry

    odo = Odometry(model, precision, mirror=mirror)
    poses, rel, fisher, entropy, spread, sigma = [], [], [], [], [], []
    with odo, tqdm(total=None if total is None else max(total - 1, 0), unit="pair", disable=not progress,
              desc="predict") as bar:
        for k, f in enumerate(frames):
            step = odo.push(f, None if times is None else float(times[k]))
            poses.append(step.pose)
            if step.relative is not None:
                rel.append(step.relative)
                fisher.append(step.fisher)
                entropy.append(step.entropy)
                spread.append(step.spread)
                if step.translation_sigma is not None:
                    sigma.append(step.translation_sigma)
                bar.update(1)
    if not rel:
        raise InputError("need at least two frames to predict a motion")
    pred = TrajectoryPrediction(np.stack(poses), np.stack(rel), np.stack(fisher), np.asarray(entropy),
                                np.stack(spread), times, np.asarray(sigma) if sigma else None)
    return pred, dict(odo.latency)


def _name_pattern(path: Path) -> str:
    """The file name with every run of digits as '#': frames of one camera share it."""
    return re.sub(r"\d+", "#", path.stem) + path.suffix.lower()


def image_kind(path: Path) -> tuple[str, int, int, str]:
    """(name pattern, width, height, 'grey' | 'colour') of an image file, from its header only."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            w, h = im.size
            mode = im.mode
    except (UnidentifiedImageError, OSError) as e:
        raise InputError(f"cannot read the image: {e}", path) from None
    grey = mode in ("1", "L", "LA", "I", "I;16", "I;16B", "I;16L", "F")
    return _name_pattern(path), w, h, "grey" if grey else "colour"


def image_folder_frames(folder: str | Path, glob: str | None = None) -> list[Path]:
    """Image files (PNG / JPEG) of a folder in name order, optionally those matching ``glob``.

    The frames must be of one kind: one name pattern (digits aside: ``000012.png`` and
    ``000013.png`` share ``#.png``), one size and one channel count (grey or colour). A
    folder holding several kinds (a grey and a colour camera, say) is an error that lists
    them: choose one with ``glob`` (``xvo run --glob``)."""
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS and p.is_file())
    if glob is not None:
        files = [p for p in files if fnmatch.fnmatchcase(p.name, glob)]
    if len(files) < 2:
        what = "PNG or JPEG" + (f" matching {glob!r}" if glob else "")
        raise InputError(f"found {len(files)} image(s) ({what}); need at least two", folder)
    kinds: dict[tuple[str, int, int, str], list[Path]] = {}
    for f in files:
        kinds.setdefault(image_kind(f), []).append(f)
    if len(kinds) > 1:
        desc = "; ".join(f"{len(v)} x {k[0]!r} ({k[1]}x{k[2]} {k[3]}, e.g. {v[0].name})" for k, v in kinds.items())
        example = next(iter(kinds))[0].replace("#", "*")
        raise InputError(f"the folder mixes {len(kinds)} kinds of images: {desc}; choose one with a glob pattern "
                         f"(glob=, or --glob on the command line, e.g. '{example}')", folder)
    return files


def _frame_number(path: Path) -> int | None:
    digits = re.findall(r"\d+", path.stem)
    return int(digits[-1]) if digits else None


def folder_times(folder: str | Path, files: list[Path], fps: float | None = None) -> tuple[np.ndarray, str]:
    """Times (N,) in seconds of the frames ``files`` of an image folder, and where they came from.

    ``fps`` given: frame k at k / fps. Else ``times.txt`` in the folder or beside it (KITTI:
    ``sequences/06/times.txt`` beside ``image_0/``): one line per frame of the folder, or
    one per frame of the whole sequence, then each file's number (the last digits of its
    name, ``000012.png`` -> line 13) picks its line. Else k / 10 s."""
    n = len(files)
    if fps is not None:
        if not fps > 0:
            raise InputError(f"fps (--fps) must be > 0, got {fps}")
        return np.arange(n) / float(fps), f"{fps:g} fps"
    folder = Path(folder)
    for cand in (folder / "times.txt", folder.parent / "times.txt"):
        if not cand.is_file():
            continue
        t = read_times(cand)
        if len(t) == n:
            return t, str(cand)
        idx = [_frame_number(f) for f in files]
        if all(i is not None and i < len(t) for i in idx):
            times = t[np.asarray(idx)]
            bad = np.nonzero(np.diff(times) <= 0)[0]
            if bad.size:
                raise InputError(f"frame numbers of {files[bad[0]].name} and {files[bad[0] + 1].name} do not "
                                 "increase: cannot take their times from times.txt", cand)
            return times, f"{cand} (by frame number)"
        raise InputError(f"times.txt has {len(t)} lines for {n} frames, and the frame numbers in the file "
                         "names do not index it; pass --fps instead", cand)
    return np.arange(n) / DEFAULT_FPS, f"{DEFAULT_FPS:g} fps (no times.txt)"


@dataclass
class InputFrames:
    """One sequence of frames to predict: the name its outputs take, its frame files, their times
    (s) and a line that says where the frames and times came from."""

    name: str
    files: list[Path]
    times: np.ndarray | None
    source: str = ""
    video: bool = False
    """Decoded from a video (``xvo run`` streams those through the live odometry)."""
    decode_s: float = 0.0
    """Seconds spent decoding the video."""


def is_dataset_root(path: Path) -> bool:
    """A folder in the common layout: ``<root>/sequences/<seq>/...``."""
    return path.is_dir() and (path / "sequences").is_dir()


def is_sequence_folder(path: Path) -> bool:
    """One sequence of a dataset in the common layout: ``<root>/sequences/<seq>`` with its frames."""
    return path.is_dir() and (path / "image_2").is_dir() and path.parent.name == "sequences"


def check_input(src: str | Path, seqs: list[str] | None = None, glob: str | None = None, name: str | None = None) -> None:
    """The checks of :func:`input_frames` that need no decoding: the path exists, and the options
    fit what it names (``xvo run`` makes them before it loads a model)."""
    from .layout import check_name

    src = Path(src)
    if not src.exists():
        raise InputError("no such file or folder", src)
    root = is_dataset_root(src)
    if seqs and not root:
        raise InputError("--seqs needs a dataset root (a folder with sequences/)", src)
    if name is not None:
        check_name(name, "--name")  # it becomes OUT/NAME.*: one file name, never a path
        if root:
            raise InputError("--name names a single input; a dataset root's outputs are named after its sequences", src)
    if glob and (src.is_file() or root or is_sequence_folder(src)):
        raise InputError("--glob filters the files of an image folder", src)


def input_frames(src: str | Path, work_dir: str | Path, seqs: list[str] | None = None, glob: str | None = None,
                 fps: float | None = None, max_side: int | None = None, name: str | None = None) -> list[InputFrames]:
    """What a path names, as sequences of frames: a dataset root in the common layout (every
    sequence, or ``seqs``), one sequence folder of it, a folder of PNG/JPEG frames (``glob``
    picks some; times from ``fps``, else a ``times.txt``, else 10 fps: :func:`folder_times`), or a
    video file, decoded at ``fps`` (default 10) with its longest side at most ``max_side`` into
    ``work_dir/frames``. ``name``: the output name of a single input (default: the folder's or
    the video's). The options that do not fit the input are errors naming the option."""
    from .layout import list_sequences

    src, work_dir = Path(src), Path(work_dir)
    check_input(src, seqs, glob, name)
    if is_dataset_root(src):
        out = []
        for seq in seqs or list_sequences(src):
            if not (src / "sequences" / seq).is_dir():
                raise InputError(f"no sequence {seq!r} in this dataset (has: {' '.join(list_sequences(src))})", src)
            out.append(InputFrames(seq, *sequence_frames(src, seq)))
        return out
    if is_sequence_folder(src):
        return [InputFrames(name or src.name, *sequence_frames(src.parent.parent, src.name))]
    if src.is_dir():
        files = image_folder_frames(src, glob)
        times, where = folder_times(src, files, fps)
        return [InputFrames(name or src.name, files, times, f"{len(files)} frames of {src}, times from {where}")]
    import time

    from .data.ingest import IngestOptions, ingest_video

    t0 = time.perf_counter()
    rate = 10.0 if fps is None else fps
    res = ingest_video(src, work_dir / "frames", seq="video", options=IngestOptions(fps=rate, max_side=max_side))
    files, times = sequence_frames(work_dir / "frames", res.seq)
    took = time.perf_counter() - t0
    return [InputFrames(name or src.stem, files, times, f"decoded {len(files)} frames of {src} at {rate:g} fps in "
                        f"{took:.1f} s", video=True, decode_s=took)]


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


def predict_sequence(model: PoseNetwork, root: str | Path, seq: str, batch_size: int = 8, progress: bool = False,
                     mirror: bool | None = None, precision: str = "auto") -> TrajectoryPrediction:
    """Predict sequence ``seq`` of a dataset in the common layout (``mirror`` and ``precision`` as
    :func:`predict_frames`)."""
    files, times = sequence_frames(root, seq)
    return predict_frames(model, read_frames(files), batch_size, progress, total=len(files), times=times,
                          precision=precision, mirror=mirror)


def reversed_pair_disagreement(model: PoseNetwork, frames: list[Path] | list[np.ndarray], forward: np.ndarray,
                               batch_size: int = 8, precision: str = "auto", mirror: bool | None = None) -> np.ndarray:
    """(N-1,) metres: :func:`xvo.geometry.forward_backward_disagreement` of the N-1 ``forward``
    pair predictions (N-1, 4, 4) of N ``frames`` (image files or uint8 arrays) against the
    model's predictions of the same pairs played backwards (one more pass over the sequence;
    ``mirror`` as :func:`predict_frames`, as ``forward`` was predicted)."""
    from .geometry import forward_backward_disagreement

    backwards = frames[::-1]
    if backwards and isinstance(backwards[0], str | Path):
        backwards = read_frames(backwards)
    back = predict_frames(model, backwards, batch_size, total=len(frames), precision=precision, mirror=mirror).relative
    return forward_backward_disagreement(forward, back[::-1])


def write_prediction(pred: TrajectoryPrediction, out_dir: str | Path, name: str = "trajectory",
                     gt: np.ndarray | None = None, plot: bool = True, plot_format: str = "png") -> dict[str, Path]:
    """Write ``<name>.txt`` (KITTI), ``<name>.tum`` (TUM), ``<name>_uncertainty.csv`` (with a
    ``sigma_t_m`` column, the translation's std, for a model that predicts it) and a plot
    ``<name>.<plot_format>`` (png, pdf or svg). Without times, frame k is at k / 10 s."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"kitti": out / f"{name}.txt", "tum": out / f"{name}.tum", "uncertainty": out / f"{name}_uncertainty.csv"}
    times = pred.times if pred.times is not None else np.arange(len(pred)) / DEFAULT_FPS
    write_kitti(paths["kitti"], pred.poses)
    write_tum(paths["tum"], times, pred.poses)
    step = np.linalg.norm(pred.relative[:, :3, 3], axis=1)
    sigma = pred.translation_sigma
    rows = ["pair,frame_from,frame_to,time,step_m,entropy,spread_x_deg,spread_y_deg,spread_z_deg"
            + (",sigma_t_m" if sigma is not None else "")]
    for k in range(len(pred.relative)):
        sx, sy, sz = pred.spread[k]
        rows.append(f"{k},{k},{k + 1},{times[k + 1]:.6f},{step[k]:.6f},{pred.entropy[k]:.6f},{sx:.6f},{sy:.6f},{sz:.6f}"
                    + (f",{sigma[k]:.6f}" if sigma is not None else ""))
    with atomic_path(paths["uncertainty"]) as tmp:
        tmp.write_text("\n".join(rows) + "\n")
    if plot:
        paths["plot"] = out / f"{name}.{plot_format}"
        from .eval.plots import plot_prediction

        plot_prediction(pred, paths["plot"], gt=gt, title=name, fmt=plot_format)
    return paths


def __getattr__(name: str):
    # plot_prediction lives with the other plots (xvo.eval.plots); imported on first use, so
    # ``import xvo.infer`` stays free of matplotlib and ``from xvo.infer import plot_prediction`` works
    if name == "plot_prediction":
        from .eval.plots import plot_prediction

        return plot_prediction
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
