"""Frame-pair datasets over the common layout, and a fast DataLoader for them.

Each item is pair (i, j = i + stride) of one sequence, a dict of tensors (batch-first after
collation; shapes below are per item, ``(H, W)`` = input size, ``(h, w)`` = label size):

==================  ============  ==========================================================
key                 shape         meaning
==================  ============  ==========================================================
img1, img2          (3, H, W)     float32 RGB in [0, 1]
T                   (4, 4)        relative pose inv(T_i) T_j (camera j in camera i), float32
R                   (3, 3)        its rotation (R = Rz Ry Rx of ``euler``)
translation         (3,)          metres
euler               (3,)          degrees, (x, y, z) order of :mod:`xvo.geometry`
pose_valid          ()            bool: the sequence has ground-truth poses
translation_valid   ()            bool: the translation label is used (False: a crop with
                                  ``augment.crop_translation`` off)
pseudo_T/R/...      as above      ``pseudo_T``, ``pseudo_R``, ``pseudo_translation``,
                                  ``pseudo_euler`` from ``pseudo/<seq>/labels.npz``
fisher              (3, 3)        the pseudo-label's matrix-Fisher parameter A
entropy             ()            its entropy (nats)
pseudo_valid        ()            bool: a kept pseudo-label exists for the pair
audio               (2, L)        float32 stereo window between the frames' timestamps
audio_valid         ()            bool
mask                (2, h, w)     uint8 class ids of both frames (0 bg, 1 vehicle, 2 ped, 255 unknown)
mask_valid          ()            bool
flow                (2, h, w)     forward flow i -> j in output pixels (u, v); a stride > 1 composes
                                  the consecutive flows (:func:`xvo.data.augment.compose_flow`)
flow_mask           (h, w)        bool, per-pixel validity of the flow
flow_valid          ()            bool
depth               (2, h, w)     metres, both frames
depth_mask          (2, h, w)     bool, per-pixel validity
depth_valid         ()            bool
seq, i, j                         sequence name and frame indices (for bookkeeping)
==================  ============  ==========================================================

A missing label is ``*_valid == False`` with zeros, never a sentinel value. Every random choice
of an item comes from ``numpy.random.default_rng([seed, epoch, index])``, so an epoch is
reproducible whatever the number of workers. With :func:`make_loader` the epoch travels with
each index (the sampler yields ``(index, epoch)``), which also works with persistent workers.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from ..errors import InputError
from ..geometry import invert_pose, rotation_to_euler
from ..layout import (
    SequenceInfo,
    frame_name,
    list_sequences,
    read_calib,
    read_depth,
    read_flow,
    read_image,
    read_mask,
    read_sequence,
)
from .audio import DEFAULT_AUDIO_LEN, AudioTrack
from .augment import (
    AugmentConfig,
    CameraRotation,
    Window,
    compose_flow,
    fit_window,
    mirror_fisher,
    mirror_relative_pose,
    photometric,
    sample_window,
    warp_flow,
    warp_image,
    warp_nearest,
    window_intrinsics,
)
from .pseudo import PseudoLabels, pseudo_path, read_pseudo_labels

LABELS = ("mask", "flow", "depth")
Key = int | tuple[int, int]


@dataclass
class _Seq:
    info: SequenceInfo
    audio: AudioTrack | None
    pseudo: dict[tuple[int, int], int]
    pseudo_labels: PseudoLabels | None
    K: np.ndarray | None = None  # intrinsics of the stored frames (calib.txt), for the camera rotation


class SequenceDataset(Dataset):
    """Pairs (i, i + stride) of the sequences of one dataset root.

    Args:
        root: dataset root (holding ``sequences/``).
        seqs: sequence names to use (default: all).
        stride: frame gap of a pair.
        size: input size (H, W) images are resized to; None keeps each sequence's own size.
        augment: crop/flip settings (:class:`AugmentConfig`); None: no augmentation.
        audio_len: samples L of the audio window; 0 or None: no audio in the items.
        labels: which dense labels to load, from ``("mask", "flow", "depth")``.
        label_size: size (h, w) of the dense labels; default ``size``.
        require_poses: refuse sequences without ground-truth poses.
        pseudo: read ``pseudo/<seq>/labels.npz`` where present.
        seed: base seed of the per-item random generator.
        uint8_images: give ``img1``/``img2`` as uint8 (3, H, W) instead of float in [0, 1]: a
            quarter of the bytes between loader processes; convert on the device with
            ``x.float().div_(255)``.
        fit: ``stretch`` resizes whole frames to ``size``; ``crop`` first takes their centred band
            of ``size``'s aspect ratio (the model's ``input_fit``, :func:`~xvo.data.augment.fit_window`).
        intrinsics: give each item ``K`` (3, 3), the first frame's intrinsics as the network sees it
            (after the crop, resize and flip), and ``K_valid`` (False where the sequence has no
            calib.txt).

    Every sequence is validated up front (contiguous frames, one time and at most one pose per
    frame); errors name the sequence and file.

    >>> ds = SequenceDataset("data/kitti", seqs=["00"], size=(384, 640))  # doctest: +SKIP
    >>> ds[0]["img1"].shape  # doctest: +SKIP
    torch.Size([3, 384, 640])
    """

    def __init__(self, root: str | Path, seqs: Sequence[str] | None = None, stride: int = 1,
                 size: tuple[int, int] | None = (384, 640), augment: AugmentConfig | None = None,
                 audio_len: int | None = DEFAULT_AUDIO_LEN, labels: Sequence[str] = LABELS,
                 label_size: tuple[int, int] | None = None, require_poses: bool = False,
                 pseudo: bool = True, seed: int = 0, uint8_images: bool = False, fit: str = "stretch",
                 intrinsics: bool = False):
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        unknown = set(labels) - set(LABELS)
        if unknown:
            raise ValueError(f"unknown labels {sorted(unknown)}; choose from {LABELS}")
        self.root = Path(root)
        self.stride = int(stride)
        self.size = tuple(size) if size is not None else None
        self.label_size = tuple(label_size) if label_size is not None else self.size
        self.augment = augment
        self.audio_len = int(audio_len or 0)
        self.labels = tuple(labels)
        self.seed = int(seed)
        self.uint8_images = bool(uint8_images)
        if fit not in ("stretch", "crop"):
            raise ValueError(f"fit must be 'stretch' or 'crop', got {fit!r}")
        self.fit = fit
        self.intrinsics = bool(intrinsics)
        self.epoch = 0
        available = list_sequences(self.root)
        names = list(seqs) if seqs is not None else available
        missing = [s for s in names if s not in available]
        if missing:
            raise InputError(f"no such sequence(s) {missing}; found {available[:20]}", self.root / "sequences")
        self.seqs: list[_Seq] = []
        for name in names:
            info = read_sequence(self.root, name, require_poses=require_poses)
            audio = AudioTrack(info.paths.audio) if (self.audio_len and info.has_audio) else None
            plabels, lookup = None, {}
            ppath = pseudo_path(self.root, name)
            if pseudo and ppath.is_file():
                plabels = read_pseudo_labels(ppath)
                if plabels.pairs.size and plabels.pairs.max() >= info.num_frames:
                    raise InputError(f"sequence {name}: pseudo-label pair index beyond its {info.num_frames} frames", ppath)
                lookup = plabels.lookup()
            K = read_calib(info.paths.calib) if info.has_calib else None
            self.seqs.append(_Seq(info, audio, lookup, plabels, K))
        counts = [max(0, s.info.num_frames - self.stride) for s in self.seqs]
        self._offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    # ------------------------------------------------------------------ indexing

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def set_epoch(self, epoch: int) -> None:
        """Epoch used for plain integer indices (the loader of :func:`make_loader` passes its own)."""
        self.epoch = int(epoch)

    def pair_steps(self) -> np.ndarray:
        """(len,) step length (m) of every pair in index order: the ground truth, else a kept
        pseudo-label's, else NaN."""
        out = []
        for s in self.seqs:
            if s.info.poses is not None:  # |t_rel| is the distance between the two camera centres
                T = s.info.poses
                out.append(np.linalg.norm(T[self.stride :, :3, 3] - T[: -self.stride, :3, 3], axis=1))
                continue
            steps = np.full(max(0, s.info.num_frames - self.stride), np.nan)
            for (i, j), row in s.pseudo.items():  # pair indices were checked against the frames on loading
                if j == i + self.stride:
                    steps[i] = np.linalg.norm(s.pseudo_labels.pose[row, :3])
            out.append(steps)
        return np.concatenate(out) if out else np.zeros(0)

    def pair(self, index: int) -> tuple[str, int, int]:
        """(sequence, i, j) of pair ``index``."""
        s, i = self._locate(index)
        return self.seqs[s].info.seq, i, i + self.stride

    def _locate(self, index: int) -> tuple[int, int]:
        if not 0 <= index < len(self):
            raise IndexError(f"pair index {index} out of range [0, {len(self)})")
        s = int(np.searchsorted(self._offsets, index, side="right")) - 1
        return s, int(index - self._offsets[s])

    def __getitem__(self, key: Key) -> dict[str, Any]:
        index, epoch = (key if isinstance(key, tuple) else (key, self.epoch))
        return self.item(int(index), int(epoch))

    def item(self, index: int, epoch: int = 0, rng_index: int | None = None) -> dict[str, Any]:
        """Pair ``index`` at ``epoch``; ``rng_index`` (default ``index``) keys the random draws."""
        s, i = self._locate(index)
        rng = np.random.default_rng([self.seed, epoch, index if rng_index is None else rng_index])
        win = sample_window(rng, self.augment)
        j = i if win.still else i + self.stride
        return self._build(self.seqs[s], j, i, win) if win.reverse else self._build(self.seqs[s], i, j, win)

    # ------------------------------------------------------------------ building an item

    def _build(self, seq: _Seq, i: int, j: int, win: Window) -> dict[str, Any]:
        info = seq.info
        im1 = read_image(info.frame_path(i))
        im2 = im1 if j == i else read_image(info.frame_path(j))  # a still pair: read once
        if im1.shape != im2.shape:
            raise InputError(f"sequence {info.seq}: frames {i} and {j} differ in size ({im1.shape[:2]} vs {im2.shape[:2]})",
                             info.frame_path(j))
        size = self.size or im1.shape[:2]
        lsize = self.label_size or size
        cropped = win.crops  # the sampled zoom, before the band of another shape narrows the window
        if self.fit == "crop":
            win = fit_window(win, *im1.shape[:2], size)
        out: dict[str, Any] = {"seq": info.seq, "i": i, "j": j}
        # the camera rotation needs intrinsics: sequences without calib.txt are not turned
        rot = CameraRotation(seq.K, win.rotation) if (win.rotates and seq.K is not None) else None
        if rot is not None:
            im2 = rot.image(im2)
        for key, im, photo in (("img1", im1, win.photo[0]), ("img2", im2, win.photo[1])):
            out[key] = _image_tensor(photometric(warp_image(im, win, size), *photo), self.uint8_images)

        # a still pair (one frame twice) has an exact label, no motion, with or without ground truth
        T = np.eye(4)
        if info.poses is not None:
            T = invert_pose(info.poses[i]) @ info.poses[j]
        if rot is not None:
            T = rot.pose(T)
        out.update(_pose_fields("", T, win.flip, info.poses is not None or win.still))
        out["translation_valid"] = torch.tensor(not (cropped and self.augment is not None
                                                     and not self.augment.crop_translation))
        if self.intrinsics:
            K = np.zeros((3, 3)) if seq.K is None else window_intrinsics(seq.K, win, im1.shape[:2], size)
            out.update(K=torch.from_numpy(K.astype(np.float32)), K_valid=torch.tensor(seq.K is not None))

        out.update(self._pseudo_fields(seq, i, j, win, rot))
        if self.audio_len:
            out.update(self._audio_fields(seq, i, j, win))
        if "mask" in self.labels:
            out.update(self._mask_fields(info, i, j, win, rot, lsize))
        if "flow" in self.labels:
            out.update(self._flow_fields(info, i, j, win, rot, lsize, im1.shape[:2]))
        if "depth" in self.labels:
            out.update(self._depth_fields(info, i, j, win, rot, lsize))
        return out

    def _pseudo_fields(self, seq: _Seq, i: int, j: int, win: Window, rot: CameraRotation | None) -> dict[str, Any]:
        """The teacher's pseudo-label of the pair (a reversed pair: the label of (j, i), inverted)."""
        pl = seq.pseudo_labels
        row, backwards = seq.pseudo.get((i, j)), False
        if row is None and j < i:
            row, backwards = seq.pseudo.get((j, i)), True
        out: dict[str, Any] = {}
        if pl is not None and row is not None:
            from ..geometry import vector_to_pose

            Tp = vector_to_pose(pl.pose[row], degrees=True)
            A = pl.fisher[row].reshape(3, 3)
            if backwards:
                Tp, A = invert_pose(Tp), A.T
            if rot is not None:
                Tp, A = rot.pose(Tp), rot.fisher(A)
            out.update(_pose_fields("pseudo_", Tp, win.flip, True))
            out["fisher"] = torch.from_numpy((mirror_fisher(A) if win.flip else A).astype(np.float32))
            out["entropy"] = torch.tensor(float(pl.entropy[row]), dtype=torch.float32)
        else:
            out.update(_pose_fields("pseudo_", np.eye(4), False, False))
            out["fisher"] = torch.zeros(3, 3)
            out["entropy"] = torch.tensor(0.0)
        return out

    def _audio_fields(self, seq: _Seq, i: int, j: int, win: Window) -> dict[str, Any]:
        info = seq.info
        if seq.audio is not None and j > i:  # neither a still pair nor a reversed one
            a, ok = seq.audio.window(float(info.times[i]), float(info.times[j]), self.audio_len)
            if win.flip:
                a = a[::-1].copy()  # mirrored world: left and right swap
        else:
            a, ok = np.zeros((2, self.audio_len), np.float32), False
        return {"audio": torch.from_numpy(a), "audio_valid": torch.tensor(ok)}

    @staticmethod
    def _mask_fields(info, i: int, j: int, win: Window, rot: CameraRotation | None,
                     lsize: tuple[int, int]) -> dict[str, Any]:
        if info.has_mask:
            m1, m2 = (read_mask(info.paths.mask_dir / frame_name(k)) for k in (i, j))
            if rot is not None:
                m2 = rot.mask(m2)
            mask = torch.from_numpy(np.stack([warp_nearest(x, win, lsize) for x in (m1, m2)]))
        else:
            mask = torch.zeros(2, *lsize, dtype=torch.uint8)
        return {"mask": mask, "mask_valid": torch.tensor(info.has_mask)}

    @staticmethod
    def _flow_fields(info, i: int, j: int, win: Window, rot: CameraRotation | None, lsize: tuple[int, int],
                     frame_size: tuple[int, int]) -> dict[str, Any]:
        files = [info.paths.flow_dir / frame_name(k) for k in range(i, j)]
        ok = win.still or (info.has_flow and j > i and all(f.is_file() for f in files))  # forward flow only
        if ok:
            if win.still:
                f, v = np.zeros((*frame_size, 2), np.float32), np.ones(frame_size, bool)
            else:  # the flow files i -> i+1, ..., j-1 -> j, composed when the gap is more than one
                f, v = read_flow(files[0])
                for later in files[1:]:
                    f, v = compose_flow(f, v, *read_flow(later))
            if rot is not None:
                f = rot.flow(f)
            f, v = warp_flow(f, v, win, lsize)
            out = {"flow": torch.from_numpy(np.ascontiguousarray(f.transpose(2, 0, 1))), "flow_mask": torch.from_numpy(v)}
        else:
            out = {"flow": torch.zeros(2, *lsize), "flow_mask": torch.zeros(*lsize, dtype=torch.bool)}
        out["flow_valid"] = torch.tensor(bool(ok))
        return out

    @staticmethod
    def _depth_fields(info, i: int, j: int, win: Window, rot: CameraRotation | None,
                      lsize: tuple[int, int]) -> dict[str, Any]:
        if info.has_depth:
            ds, vs = zip(*(read_depth(info.paths.depth_dir / frame_name(k)) for k in (i, j)), strict=True)
            if rot is not None:
                d2, v2 = rot.depth(ds[1], vs[1])
                ds, vs = (ds[0], d2), (vs[0], v2)
            out = {"depth": torch.from_numpy(np.stack([warp_nearest(d, win, lsize) for d in ds])),
                   "depth_mask": torch.from_numpy(np.stack([warp_nearest(v, win, lsize) for v in vs]))}
        else:
            out = {"depth": torch.zeros(2, *lsize), "depth_mask": torch.zeros(2, *lsize, dtype=torch.bool)}
        out["depth_valid"] = torch.tensor(info.has_depth)
        return out


def _image_tensor(img: np.ndarray, uint8: bool = False) -> torch.Tensor:
    t = torch.from_numpy(img).permute(2, 0, 1)
    return t.contiguous() if uint8 else t.float().div_(255.0)


def _pose_fields(prefix: str, T: np.ndarray, flip: bool, valid: bool) -> dict[str, torch.Tensor]:
    if flip and valid:
        T = mirror_relative_pose(T)
    T = np.asarray(T, np.float64)
    return {
        f"{prefix}T": torch.from_numpy(T.astype(np.float32)),
        f"{prefix}R": torch.from_numpy(T[:3, :3].astype(np.float32)),
        f"{prefix}translation": torch.from_numpy(T[:3, 3].astype(np.float32)),
        f"{prefix}euler": torch.from_numpy(rotation_to_euler(T[:3, :3], degrees=True).astype(np.float32)),
        f"{'pose' if not prefix else 'pseudo'}_valid": torch.tensor(bool(valid)),
    }


class ConcatPairs(Dataset):
    """Several :class:`SequenceDataset` (e.g. several roots) as one; keys as for one dataset.

    Random draws are keyed by the *global* index, so items differ across the parts."""

    def __init__(self, datasets: Sequence[SequenceDataset]):
        if not datasets:
            raise ValueError("ConcatPairs needs at least one dataset")
        self.datasets = list(datasets)
        self._ends = np.cumsum([len(d) for d in self.datasets]).tolist()
        self.epoch = 0

    def __len__(self) -> int:
        return int(self._ends[-1])

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def pair_steps(self) -> np.ndarray:
        """(len,) step length (m) of every pair, the parts in order (:meth:`SequenceDataset.pair_steps`)."""
        return np.concatenate([d.pair_steps() for d in self.datasets])

    def __getitem__(self, key: Key) -> dict[str, Any]:
        index, epoch = (key if isinstance(key, tuple) else (key, self.epoch))
        if not 0 <= index < len(self):
            raise IndexError(f"pair index {index} out of range [0, {len(self)})")
        d = bisect.bisect_right(self._ends, index)
        local = index - (self._ends[d - 1] if d else 0)
        return self.datasets[d].item(int(local), int(epoch), rng_index=int(index))


def make_dataset(roots: str | Path | Sequence[str | Path], **kwargs: Any) -> SequenceDataset | ConcatPairs:
    """One root -> :class:`SequenceDataset`; several -> :class:`ConcatPairs` (same ``kwargs``)."""
    if isinstance(roots, (str, Path)):
        return SequenceDataset(roots, **kwargs)
    parts = [SequenceDataset(r, **kwargs) for r in roots]
    return parts[0] if len(parts) == 1 else ConcatPairs(parts)


# --------------------------------------------------------------------------- loading


def speed_balance_weights(steps: np.ndarray, strength: float, bin_m: float = 0.1, top_m: float = 1.5) -> np.ndarray:
    """(N,) sampling weights, mean 1, that even out the step lengths ``steps`` (N,) metres.

    Steps fall in bins of ``bin_m`` up to ``top_m`` and one bin above; a pair in a bin of n pairs
    weighs n^-strength (0: all alike; 1: every occupied bin drawn equally often). A pair of
    unknown step (NaN) weighs the labelled pairs' mean.

    >>> w = speed_balance_weights(np.array([0.55, 0.52, 0.58, 0.05]), 1.0)
    >>> w.round(2).tolist()  # three cruising pairs share one bin, the creeping pair has its own
    [0.67, 0.67, 0.67, 2.0]
    """
    steps = np.asarray(steps, np.float64)
    known = np.isfinite(steps)
    w = np.ones(len(steps))
    if known.any():
        bins = np.minimum((steps[known] / bin_m).astype(np.int64), int(round(top_m / bin_m)))
        counts = np.bincount(bins)
        w[known] = counts[bins].astype(np.float64) ** -float(strength)
        w[~known] = w[known].mean()
    return w / w.mean() if len(w) else w


class PairSampler(Sampler):
    """Shuffled (or ordered) pair indices, yielded as ``(index, epoch)``; call :meth:`set_epoch`.

    With ``num_replicas`` > 1 each rank takes every ``num_replicas``-th index of the same
    permutation (padded by wrapping so all ranks get the same count), as DistributedSampler.
    With ``weights`` (length,) an epoch is ``length`` draws with replacement in proportion to
    them instead of a permutation (:func:`speed_balance_weights`); determinism and ``skip`` hold."""

    def __init__(self, length: int, shuffle: bool = True, seed: int = 0, num_replicas: int = 1, rank: int = 0,
                 weights: np.ndarray | None = None):
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} not in [0, {num_replicas})")
        if weights is not None:
            weights = np.asarray(weights, np.float64)
            if len(weights) != length or not np.all(np.isfinite(weights) & (weights >= 0)) or not weights.any():
                raise ValueError(f"weights: expected {length} finite non-negative values, not all zero")
        self.weights = None if weights is None else torch.from_numpy(weights)
        self.length, self.shuffle, self.seed = int(length), shuffle, int(seed)
        self.num_replicas, self.rank = int(num_replicas), int(rank)
        self.epoch = 0
        self.skip = 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        """Select the epoch's permutation; ``skip`` drops this rank's first indices of it (a run
        resumed mid-epoch continues with the pairs it had not seen, without loading the others)."""
        self.epoch = int(epoch)
        self.skip = max(0, int(skip))

    def __len__(self) -> int:
        return max(0, math.ceil(self.length / self.num_replicas) - self.skip)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            if self.weights is not None:
                order = torch.multinomial(self.weights, self.length, replacement=True, generator=g).tolist()
            else:
                order = torch.randperm(self.length, generator=g).tolist()
        else:
            order = list(range(self.length))
        total = math.ceil(self.length / self.num_replicas) * self.num_replicas
        if order and total > len(order):
            order += order[: total - len(order)]
        epoch = self.epoch
        share = order[self.rank : total : self.num_replicas][self.skip :]
        return iter([(idx, epoch) for idx in share])


def _worker_init(worker_id: int) -> None:
    import cv2

    cv2.setNumThreads(0)  # one decoding thread per worker; the workers are the parallelism
    torch.set_num_threads(1)


def make_loader(dataset: Dataset, batch_size: int, workers: int = 2, shuffle: bool = True, seed: int = 0,
                drop_last: bool = True, pin_memory: bool | None = None, prefetch_factor: int = 4,
                num_replicas: int = 1, rank: int = 0, persistent_workers: bool = True,
                multiprocessing_context: str | None = None, weights: np.ndarray | None = None) -> DataLoader:
    """A DataLoader tuned for pair datasets: persistent workers, pinned memory when CUDA is there,
    cv2 single-threaded per worker, and a :class:`PairSampler` (``loader.sampler.set_epoch(e)``
    each epoch; the epoch reaches the workers with every index; ``weights`` as there)."""
    sampler = PairSampler(len(dataset), shuffle=shuffle, seed=seed, num_replicas=num_replicas, rank=rank,
                          weights=weights)
    if pin_memory is None:
        pin_memory = torch.cuda.is_available()
    kwargs: dict[str, Any] = {}
    if workers > 0:
        kwargs.update(persistent_workers=persistent_workers, prefetch_factor=prefetch_factor,
                      worker_init_fn=_worker_init, multiprocessing_context=multiprocessing_context)
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=workers,
                      pin_memory=pin_memory, drop_last=drop_last, **kwargs)
