"""SequenceDataset / ConcatPairs / make_loader: labels, masks for missing labels, audio windows,
determinism, pseudo-labels and clear errors for bad datasets."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xvo import layout
from xvo.data import (
    AugmentConfig,
    ConcatPairs,
    PairSampler,
    SequenceDataset,
    make_dataset,
    make_loader,
)
from xvo.data.audio import AudioTrack, fit_length
from xvo.data.pseudo import read_pseudo_labels, write_pseudo_labels
from xvo.errors import InputError
from xvo.geometry import euler_to_rotation, invert_pose, mirror_pose, pose_to_vector

AUG = AugmentConfig(crop_prob=1.0, flip_prob=0.5)


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("size", [(32, 48), None])
def test_item_shapes_and_pose_label(tmp_path, make_sequence, stride, size):
    T = make_sequence(tmp_path, n=5, size=(40, 64), mask=True, depth=True, flow=True)
    ds = SequenceDataset(tmp_path, stride=stride, size=size, audio_len=400)
    assert len(ds) == 5 - stride
    H, W = size or (40, 64)
    for idx in range(len(ds)):
        it = ds[idx]
        i, j = it["i"], it["j"]
        assert (i, j) == (idx, idx + stride) and ds.pair(idx) == ("00", i, j)
        assert it["img1"].shape == it["img2"].shape == (3, H, W) and it["img1"].dtype == torch.float32
        assert 0 <= float(it["img1"].min()) and float(it["img1"].max()) <= 1
        rel = invert_pose(T[i]) @ T[j]
        np.testing.assert_allclose(it["T"].numpy(), rel, atol=1e-5)
        np.testing.assert_allclose(it["translation"].numpy(), rel[:3, 3], atol=1e-5)
        np.testing.assert_allclose(it["euler"].numpy(), pose_to_vector(rel)[3:], atol=1e-4)
        np.testing.assert_allclose(euler_to_rotation(it["euler"].double().numpy(), degrees=True), it["R"].numpy(), atol=1e-5)
        assert it["pose_valid"] and it["audio_valid"] and it["mask_valid"] and it["depth_valid"]
        assert it["audio"].shape == (2, 400)
        assert it["mask"].shape == (2, H, W) and it["mask"].dtype == torch.uint8
        assert set(it["mask"].unique().tolist()) <= {0, 1, 2}
        assert it["depth"].shape == it["depth_mask"].shape == (2, H, W)
        assert it["flow"].shape == (2, H, W) and it["flow_mask"].shape == (H, W)
        assert it["flow_valid"]  # flow files are i -> i+1; a stride of 2 composes two of them
        if size is None:  # each step moves (x, y) by (0.1 x - 2, 0.05 y + 1); two steps compose to
            u, v = (0.1 * 30 - 2, 0.05 * 10 + 1) if stride == 1 else (0.21 * 30 - 4.2, 0.1025 * 10 + 2.05)
            np.testing.assert_allclose(it["flow"][:, 10, 30].numpy(), [u, v], atol=0.05)
            assert bool(it["flow_mask"][10, 30]) and not it["flow_mask"][:, :2].any()


def test_missing_labels_are_masked_zeros(tmp_path, make_sequence):
    make_sequence(tmp_path, n=3, poses=False, audio=False)
    it = SequenceDataset(tmp_path, size=(20, 32), audio_len=64)[0]
    for key in ("pose", "pseudo", "audio", "mask", "flow", "depth"):
        assert not bool(it[f"{key}_valid"]), key
    assert torch.equal(it["T"], torch.eye(4)) and not it["translation"].any() and not it["euler"].any()
    for key in ("audio", "mask", "flow", "flow_mask", "depth", "depth_mask", "fisher"):
        assert not it[key].any(), key
    assert it["mask"].shape == (2, 20, 32)


def test_labels_can_be_left_out(tmp_path, make_sequence):
    make_sequence(tmp_path, n=3, mask=True)
    it = SequenceDataset(tmp_path, size=(20, 32), audio_len=0, labels=("mask",))[0]
    assert "audio" not in it and "flow" not in it and "depth" not in it and it["mask_valid"]
    with pytest.raises(ValueError, match="unknown labels"):
        SequenceDataset(tmp_path, labels=("normals",))


def test_label_size_independent_of_input_size(tmp_path, make_sequence):
    make_sequence(tmp_path, n=3, mask=True, depth=True, flow=True)
    it = SequenceDataset(tmp_path, size=(32, 48), label_size=(16, 24), audio_len=0)[0]
    assert it["img1"].shape == (3, 32, 48)
    assert it["mask"].shape == it["depth"].shape == it["flow"].shape == (2, 16, 24)
    # flow 0.1 x - 2 (u) at the label resolution: halved twice over (64 -> 24 px wide)
    np.testing.assert_allclose(it["flow"][0, 5, 10].item(), (0.1 * ((10 + 0.5) * 64 / 24 - 0.5) - 2.0) * 24 / 64, atol=0.15)


def test_audio_window_matches_file(tmp_path, make_sequence):
    make_sequence(tmp_path, n=4)
    ds = SequenceDataset(tmp_path, size=(20, 32), audio_len=4410)
    wav, rate = layout.read_audio(layout.SequencePaths(tmp_path, "00").audio)
    times = layout.read_times(layout.SequencePaths(tmp_path, "00").times)
    for i in range(3):
        a, b = layout.audio_window(times, i)
        np.testing.assert_allclose(ds[i]["audio"].numpy(), wav[a:b].T, atol=1e-6)


def test_audio_window_resampled_for_stride_and_padded_at_end(tmp_path, make_sequence):
    make_sequence(tmp_path, n=5)
    ds = SequenceDataset(tmp_path, size=(20, 32), stride=2, audio_len=4410)
    it = ds[0]
    assert it["audio"].shape == (2, 4410)
    np.testing.assert_allclose(it["audio"][1].numpy(), 0.25, atol=2e-3)  # constant channel survives
    track = AudioTrack(layout.SequencePaths(tmp_path, "00").audio)
    w, ok = track.window(0.45, 0.55, 1000)  # the file ends at 0.5 s: second half is padding
    assert ok and w.shape == (2, 1000) and np.abs(w[:, 520:]).max() < 1e-3 and w[1, :480].min() > 0.2
    w, ok = track.window(10.0, 10.1, 100)
    assert not ok and not w.any()


@pytest.mark.parametrize("n,L", [(4410, 4410), (4411, 4410), (8820, 4410), (2205, 4410), (7, 3)])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_fit_length_keeps_tone(n, L, dtype):
    rate = n / 0.1  # n samples span 0.1 s
    t = np.arange(n) / rate
    x = np.stack([np.sin(2 * np.pi * 50 * t), np.full(n, 0.3)], 1).astype(dtype)
    y = fit_length(x, L)
    assert y.shape == (L, 2) and y.dtype == np.float32
    if n >= 100:
        t2 = (np.arange(L) + 0.5) * (0.1 / L) - 0.5 / rate
        core = slice(L // 10, L - L // 10)
        np.testing.assert_allclose(y[core, 0], np.sin(2 * np.pi * 50 * t2[core]), atol=0.03)
    np.testing.assert_allclose(y[:, 1], 0.3, atol=0.02)


def test_deterministic_given_seed_epoch_index(tmp_path, make_sequence):
    make_sequence(tmp_path, n=6, flow=True)
    a = SequenceDataset(tmp_path, size=(24, 40), augment=AUG, seed=3)
    b = SequenceDataset(tmp_path, size=(24, 40), augment=AUG, seed=3)
    for idx in range(len(a)):
        x, y = a[(idx, 2)], b[(idx, 2)]
        for k in x:
            if isinstance(x[k], torch.Tensor):
                assert torch.equal(x[k], y[k]), k
    differs = [not torch.equal(a[(k, 0)]["img1"], a[(k, 1)]["img1"]) for k in range(len(a))]
    assert any(differs)  # another epoch draws other crops
    c = SequenceDataset(tmp_path, size=(24, 40), augment=AUG, seed=4)
    assert any(not torch.equal(a[(k, 0)]["img1"], c[(k, 0)]["img1"]) for k in range(len(a)))


def test_flip_mirrors_pose_flow_and_audio(tmp_path, make_sequence):
    T = make_sequence(tmp_path, n=3, flow=True)
    plain = SequenceDataset(tmp_path, size=(40, 64), audio_len=4410)
    flip = SequenceDataset(tmp_path, size=(40, 64), audio_len=4410, augment=AugmentConfig(crop_prob=0, flip_prob=1))
    p, f = plain[0], flip[0]
    np.testing.assert_allclose(f["T"].numpy(), mirror_pose(invert_pose(T[0]) @ T[1]), atol=1e-5)
    np.testing.assert_allclose(f["translation"].numpy(), p["translation"].numpy() * [-1, 1, 1], atol=1e-6)
    np.testing.assert_allclose(f["euler"].numpy(), p["euler"].numpy() * [1, -1, -1], atol=1e-4)
    assert torch.equal(f["img1"], p["img1"].flip(-1))
    assert torch.equal(f["flow"][0], -p["flow"][0].flip(-1)) and torch.equal(f["flow"][1], p["flow"][1].flip(-1))
    assert torch.equal(f["audio"], p["audio"].flip(0))


def test_pseudo_labels_roundtrip_and_flip(tmp_path, make_sequence):
    make_sequence(tmp_path, n=4, poses=False)
    A = np.diag([5.0, 6.0, 7.0]) + np.array([[0, 1, 2], [3, 0, 4], [5, 6, 0]])
    write_pseudo_labels(tmp_path, "00", [[0, 1], [1, 2], [2, 3]], [[0.1, 0, 1, 1, 2, 3]] * 3, [A.ravel()] * 3,
                        [-6.0, -5.0, -7.0], keep=[True, False, True])
    pl = read_pseudo_labels(tmp_path / "pseudo/00/labels.npz")
    assert pl.pairs.shape == (3, 2) and list(pl.keep) == [True, False, True]
    ds = SequenceDataset(tmp_path, size=(20, 32), audio_len=0)
    it = ds[0]
    assert it["pseudo_valid"] and not it["pose_valid"]
    np.testing.assert_allclose(it["pseudo_translation"].numpy(), [0.1, 0, 1], atol=1e-6)
    np.testing.assert_allclose(it["pseudo_euler"].numpy(), [1, 2, 3], atol=1e-4)
    np.testing.assert_allclose(it["fisher"].numpy(), A, atol=1e-6)
    assert it["entropy"].item() == -6.0
    assert not ds[1]["pseudo_valid"]  # filtered out
    fl = SequenceDataset(tmp_path, size=(20, 32), audio_len=0, augment=AugmentConfig(crop_prob=0, flip_prob=1))[0]
    F = np.diag([-1.0, 1, 1])
    np.testing.assert_allclose(fl["fisher"].numpy(), F @ A @ F, atol=1e-6)
    np.testing.assert_allclose(fl["pseudo_euler"].numpy(), [1, -2, -3], atol=1e-4)
    # tr(A^T R) is invariant when both are mirrored
    R = fl["pseudo_R"].double().numpy()
    assert np.trace(fl["fisher"].double().numpy().T @ R) == pytest.approx(np.trace(A.T @ it["pseudo_R"].double().numpy()))


def test_bad_pseudo_file_is_clear(tmp_path, make_sequence):
    make_sequence(tmp_path, n=3)
    (tmp_path / "pseudo/00").mkdir(parents=True)
    np.savez(tmp_path / "pseudo/00/labels.npz", pairs=np.zeros((2, 2), np.int64), pose=np.zeros((2, 5)))
    with pytest.raises(InputError, match=r"labels\.npz: pseudo-label archive lacks \['fisher', 'entropy'\]"):
        SequenceDataset(tmp_path)
    write_pseudo_labels(tmp_path, "00", [[0, 9]], np.zeros((1, 6)), np.zeros((1, 9)), [0.0])
    with pytest.raises(InputError, match="beyond its 3 frames"):
        SequenceDataset(tmp_path)


def test_missing_frame_is_clear(tmp_path, make_sequence):
    make_sequence(tmp_path, n=5)
    (tmp_path / "sequences/00/image_2/000002.png").unlink()
    with pytest.raises(InputError, match=r"sequence 00: frame 000002\.png is missing"):
        SequenceDataset(tmp_path)


def test_pose_count_mismatch_is_clear(tmp_path, make_sequence):
    make_sequence(tmp_path, n=5)
    lines = (tmp_path / "poses/00.txt").read_text().splitlines()
    (tmp_path / "poses/00.txt").write_text("\n".join(lines[:4]) + "\n")
    with pytest.raises(InputError, match=r"poses/00\.txt: sequence 00: 4 poses for 5 frames"):
        SequenceDataset(tmp_path)


def test_unreadable_image_is_clear(tmp_path, make_sequence):
    make_sequence(tmp_path, n=3)
    (tmp_path / "sequences/00/image_2/000001.png").write_bytes(b"\x89PNG broken")
    ds = SequenceDataset(tmp_path, size=(20, 32))
    with pytest.raises(InputError, match=r"image_2/000001\.png: unreadable or corrupt image"):
        ds[0]


def test_unknown_sequence_and_require_poses(tmp_path, make_sequence):
    make_sequence(tmp_path, n=3, poses=False)
    with pytest.raises(InputError, match=r"no such sequence\(s\) \['07'\]"):
        SequenceDataset(tmp_path, seqs=["07"])
    with pytest.raises(InputError, match="no pose file"):
        SequenceDataset(tmp_path, require_poses=True)


def test_concat_roots_and_sampler(tmp_path, make_sequence):
    make_sequence(tmp_path / "a", n=4)
    make_sequence(tmp_path / "b", seq="x", n=3, poses=False)
    ds = make_dataset([tmp_path / "a", tmp_path / "b"], size=(20, 32), audio_len=0)
    assert isinstance(ds, ConcatPairs) and len(ds) == 5
    assert [ds[k]["seq"] for k in range(5)] == ["00"] * 3 + ["x"] * 2
    assert [bool(ds[k]["pose_valid"]) for k in range(5)] == [True] * 3 + [False] * 2
    with pytest.raises(IndexError):
        ds[5]
    s0, s1 = PairSampler(10, seed=1, num_replicas=3, rank=0), PairSampler(10, seed=1, num_replicas=3, rank=2)
    assert len(s0) == 4 and len(list(s0)) == len(list(s1)) == 4
    both = [k for k, _ in s0] + [k for k, _ in PairSampler(10, seed=1, num_replicas=3, rank=1)] + [k for k, _ in s1]
    assert set(both) == set(range(10))
    s0.set_epoch(5)
    assert all(e == 5 for _, e in s0)


def test_loader_reproducible_across_workers_and_epochs(tmp_path, make_sequence):
    make_sequence(tmp_path, n=7, flow=True)
    ds = SequenceDataset(tmp_path, size=(24, 40), augment=AUG, audio_len=256, seed=1)

    def epoch_batches(loader, epoch):
        loader.sampler.set_epoch(epoch)
        return [b for b in loader]

    l0 = make_loader(ds, batch_size=2, workers=0, seed=7)
    l2 = make_loader(ds, batch_size=2, workers=2, seed=7)
    assert l2.persistent_workers and len(l0) == 3  # 6 pairs, drop_last
    for epoch in (0, 1):
        a, b = epoch_batches(l0, epoch), epoch_batches(l2, epoch)
        assert len(a) == len(b) == 3
        for x, y in zip(a, b, strict=True):
            assert x["seq"] == y["seq"] and torch.equal(x["i"], y["i"])
            for k in ("img1", "flow", "audio", "T"):
                assert torch.equal(x[k], y[k]), k
    e0, e1 = epoch_batches(l2, 0), epoch_batches(l2, 1)
    assert not all(torch.equal(x["i"], y["i"]) for x, y in zip(e0, e1, strict=True))
    assert e0[0]["img1"].shape == (2, 3, 24, 40) and e0[0]["pose_valid"].dtype == torch.bool


def test_uint8_images_match_float(tmp_path, make_sequence):
    make_sequence(tmp_path, n=3)
    a = SequenceDataset(tmp_path, size=(24, 40), augment=AUG, audio_len=0)[(1, 3)]
    b = SequenceDataset(tmp_path, size=(24, 40), augment=AUG, audio_len=0, uint8_images=True)[(1, 3)]
    assert b["img1"].dtype == torch.uint8 and b["img1"].shape == (3, 24, 40)
    assert torch.equal(b["img2"].float().div_(255), a["img2"])


# ---------------------------------------------------------------- speed-balanced sampling


@pytest.mark.parametrize("strength", [0.0, 0.5, 1.0])
def test_speed_balance_weights_even_out_the_step_bins(strength):
    """Mostly cruising (0.5-1 m), some creeping (0.1-0.3 m), a few unknown: strength 1 gives every
    occupied 0.1 m bin the same total weight, 0 changes nothing, 0.5 lies between."""
    from xvo.data.dataset import speed_balance_weights

    rng = np.random.default_rng(0)
    steps = np.concatenate([rng.uniform(0.5, 1.0, 900), rng.uniform(0.1, 0.3, 100), [np.nan] * 10, [2.4, 7.0]])
    w = speed_balance_weights(steps, strength)
    assert w.shape == steps.shape and np.all(w > 0) and w.mean() == pytest.approx(1.0)
    known = np.isfinite(steps)
    bins = np.minimum((steps[known] / 0.1).astype(int), 15)
    per_bin = np.bincount(bins, weights=w[known])[np.unique(bins)]
    creeping = w[known][steps[known] < 0.3].sum() / w[known].sum()
    if strength == 0.0:
        assert np.allclose(w, 1.0)
    elif strength == 1.0:
        assert np.allclose(per_bin, per_bin[0])  # every occupied bin alike; 2.4 and 7.0 m share one
        assert creeping == pytest.approx(2 / 8)
    else:
        assert 0.1 < creeping < 2 / 8
    assert np.allclose(w[~known], w[known].mean())  # unknown steps weigh the labelled mean


def test_weighted_sampler_draws_in_proportion_reproducibly_and_resumes():
    w = np.array([1.0, 1.0, 2.0, 0.0, 4.0])
    s = PairSampler(5, seed=3, weights=w)
    counts = np.zeros(5)
    for e in range(400):
        s.set_epoch(e)
        idx = [k for k, _ in s]
        assert len(idx) == 5
        counts += np.bincount(idx, minlength=5)
    assert counts[3] == 0
    np.testing.assert_allclose(counts / counts.sum(), w / w.sum(), atol=0.02)
    s.set_epoch(7)
    first = list(s)
    s.set_epoch(7, skip=2)
    assert list(s) == first[2:]
    s.set_epoch(8)
    assert list(s) != first  # another epoch, other draws
    with pytest.raises(ValueError, match="weights"):
        PairSampler(5, weights=np.ones(4))
    with pytest.raises(ValueError, match="weights"):
        PairSampler(2, weights=np.array([np.nan, 1.0]))


def test_pair_steps_are_the_labels_step_lengths(tmp_path, make_sequence):
    """Ground truth where there is some, kept pseudo-labels else, NaN for the rest, in index order."""
    make_sequence(tmp_path / "a", n=4)
    make_sequence(tmp_path / "b", seq="x", n=4, poses=False)
    write_pseudo_labels(tmp_path / "b", "x", [[0, 1], [1, 2], [2, 3]], [[0.3, 0, 0.4, 1, 2, 3]] * 3,
                        [np.eye(3).ravel()] * 3, [-6.0, -5.0, -7.0], keep=[True, False, True])
    ds = make_dataset([tmp_path / "a", tmp_path / "b"], size=(20, 32), audio_len=0)
    steps = ds.pair_steps()
    want = [float(ds[k]["translation"].norm()) for k in range(3)]
    np.testing.assert_allclose(steps[:3], want, rtol=1e-5)
    np.testing.assert_allclose(steps[[3, 5]], [0.5, 0.5])  # |(0.3, 0, 0.4)|
    assert np.isnan(steps[4]) and len(steps) == len(ds)  # filtered out: unknown


def test_bad_speed_balance_is_clear():
    from xvo.train.config import TrainConfig

    with pytest.raises(InputError, match="speed_balance"):
        TrainConfig(speed_balance=1.5)
