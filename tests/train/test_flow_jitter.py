"""Scene-depth jitter above the horizon (``flow_depth_jitter``): a gain on the translation's flow is
the same drive past a nearer or farther scene, the road and the rotation keep their flow."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from xvo.errors import InputError
from xvo.geometry import relative_poses, rotation_flow
from xvo.layout import MASK_BACKGROUND, read_calib, read_depth, read_flow, read_mask, read_sequence
from xvo.model import model_config
from xvo.model.peer import DepthGain
from xvo.train.config import OptimConfig, SplitConfig, TrainConfig
from xvo.train.flow_jitter import HORIZON_RAMP, above_horizon_gain, depth_jitter
from xvo.train.setup import build_dataset
from xvo.train.trainer import train

FLOW_MODEL = ["input_size=[48,160]", "cnn.channels=[8,16,16,16,16]", "cnn.texture=true"]


def _flow_of_scene(K: np.ndarray, T: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(H, W, 2) flow of a static scene of ``depth`` (H, W) seen by a camera moving by ``T`` (4, 4)."""
    H, W = depth.shape
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    p = np.stack([xs, ys, np.ones_like(xs)], -1)
    X = depth[..., None] * (p @ np.linalg.inv(K).T)
    X2 = (X - T[:3, 3]) @ T[:3, :3]  # R^T (X - t), row-wise
    q = X2 @ K.T
    return q[..., :2] / q[..., 2:] - p[..., :2]


@pytest.mark.parametrize("gain", [0.5, 1.6, 2.0])
def test_a_gain_is_the_same_drive_past_a_scene_that_much_nearer(tiny_dataset, gain):
    """On a rendered pair: the label flow is the static scene's (the conventions agree), and above
    the horizon (where the jitter acts) the label with its translation part times k is the flow of
    the same drive with every depth / k, to first order in step / depth."""
    seq = read_sequence(tiny_dataset, "00")
    d = tiny_dataset / "sequences" / "00"
    K = read_calib(d / "calib.txt")
    i = 3
    T = relative_poses(seq.poses)[i]
    flow, valid = read_flow(d / "flow" / f"{i:06d}.png")
    depth, dvalid = read_depth(d / "depth" / f"{i:06d}.png")
    static = valid & dvalid & (read_mask(d / "mask" / f"{i:06d}.png") == MASK_BACKGROUND)
    assert static.mean() > 0.3
    err = np.linalg.norm(_flow_of_scene(K, T, depth) - flow, axis=-1)[static]
    assert np.median(err) < 0.05

    rot = torch.from_numpy(rotation_flow(T[None, :3, :3], K[None], *depth.shape)).permute(0, 3, 1, 2)
    gained = DepthGain(torch.full((1, 1, *depth.shape), gain), rot).apply(torch.from_numpy(flow)[None].permute(0, 3, 1, 2))
    nearer = _flow_of_scene(K, T, depth / gain)
    upper = static.copy()
    upper[int(np.ceil(K[1, 2])):] = False
    assert upper.sum() > 100
    moved = np.linalg.norm(nearer - flow, axis=-1)[upper]
    err = np.linalg.norm(gained[0].permute(1, 2, 0).numpy() - nearer, axis=-1)[upper]
    assert np.median(moved) > 0.1  # the gain changes the flow ...
    assert np.median(err) < 0.2 * np.median(moved)  # ... as a nearer scene would (first order: 3-11 % here)


@pytest.mark.parametrize("batch", [1, 5])
def test_the_gain_is_one_on_and_below_the_horizon_and_within_range_above(batch):
    K = torch.tensor([[120.0, 0.0, 79.5], [0.0, 120.0, 20.0], [0.0, 0.0, 1.0]]).repeat(batch, 1, 1)
    valid = torch.ones(batch, dtype=torch.bool)
    valid[-1] = batch == 1  # the last pair of a batch of several has no intrinsics
    gain = above_horizon_gain(K, valid, (48, 160), 2.0, torch.Generator().manual_seed(1))
    assert gain.shape == (batch, 1, 48, 160)
    assert torch.all(gain[:, :, 20:] == 1.0)
    top = gain[:, 0, : 20 - int(np.ceil(HORIZON_RAMP * 48)), 0]
    assert torch.all((top >= 0.5) & (top <= 2.0)) and torch.all(top == top[:, :1])  # one factor a pair
    if batch > 1:
        assert torch.all(gain[-1] == 1.0) and len(set(top[:-1, 0].tolist())) == batch - 1
    again = above_horizon_gain(K, valid, (48, 160), 2.0, torch.Generator().manual_seed(1))
    assert torch.equal(gain, again)


def test_depth_jitter_keeps_the_rotation_and_leaves_pairs_without_a_pose_alone():
    from xvo.geometry import euler_to_rotation

    R = euler_to_rotation(torch.tensor([[0.0, 2.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64), degrees=True)
    K = torch.tensor([[120.0, 0.0, 79.5], [0.0, 120.0, 23.5], [0.0, 0.0, 1.0]]).repeat(2, 1, 1)
    batch = {"R": R.float(), "K": K, "K_valid": torch.tensor([True, True]), "pose_valid": torch.tensor([True, False])}
    dg = depth_jitter(batch, (48, 160), 3.0, torch.Generator().manual_seed(0))
    torch.testing.assert_close(dg.apply(dg.rotation), dg.rotation)  # a turn alone: nothing to scale
    assert torch.all(dg.gain[1] == 1.0) and not torch.all(dg.gain[0] == 1.0)
    flow = dg.rotation + torch.ones(2, 2, 48, 160)
    out = dg.apply(flow)
    torch.testing.assert_close(out[1], flow[1])
    torch.testing.assert_close(out[0, :, 40:], flow[0, :, 40:])  # below the horizon: unchanged


def test_training_with_the_jitter_reads_intrinsics_and_runs(tiny_dataset, tmp_path):
    cfg = TrainConfig(name="j", out=str(tmp_path / "run"), model="flow-cnn", model_overrides=FLOW_MODEL,
                      data=[SplitConfig(root=str(tiny_dataset), seqs=["00", "01"])],
                      optim=OptimConfig(name="adamw", lr=1e-3), epochs=50, max_steps=3, batch_size=4, workers=0,
                      log_every=1, ckpt_every=0, device="cpu", exact_flow_prob=0.5, flow_depth_jitter=2.0)
    ds = build_dataset(cfg.data, model_config("flow-cnn", overrides=FLOW_MODEL), cfg, train=True)
    item = ds[0]
    assert bool(item["K_valid"]) and item["K"][0, 0] > 0 and 0 < item["K"][1, 2] < 48
    res = train(cfg, progress=False)
    assert res.steps == 3 and np.isfinite(res.last_loss)


def test_replace_rescale_gives_every_pair_with_an_exact_flow_one_or_the_other(tiny_dataset, tmp_path):
    from xvo.train.trainer import _Loop

    cfg = TrainConfig(name="r", out=str(tmp_path / "run"), model="flow-cnn", model_overrides=FLOW_MODEL,
                      data=[SplitConfig(root=str(tiny_dataset), seqs=["00"])], epochs=1, max_steps=1, batch_size=6,
                      workers=0, device="cpu", exact_flow_prob=0.5, exact_flow_use="replace-rescale")
    ds = build_dataset(cfg.data, model_config("flow-cnn", overrides=FLOW_MODEL), cfg, train=True)
    batch = torch.utils.data.default_collate([ds[i] for i in range(6)])
    trainer = _Loop.__new__(_Loop)  # only the flow draw is exercised: no model, no loader
    trainer.cfg, trainer.global_step = cfg, 0
    args = trainer._exact_flow(batch, "cpu")
    carried = ~torch.isnan(args["flow"]).flatten(1).all(1)
    assert torch.equal(carried, batch["flow_valid"].bool()) and bool(carried.all())
    drawn = carried & ~args["rescale_dis"]
    assert 0 < int(drawn.sum()) < 6  # some pairs read the exact flow, the rest DIS rescaled to it
    replace = dataclasses.replace(cfg, exact_flow_use="replace")
    trainer.cfg = replace
    plain = trainer._exact_flow(batch, "cpu")
    assert plain["rescale_dis"] is False
    assert torch.equal(~torch.isnan(plain["flow"]).flatten(1).all(1), drawn)  # the same draw


def test_the_jitter_is_a_factor_of_at_least_one_for_flow_networks_only(tmp_path):
    with pytest.raises(InputError, match="flow_depth_jitter"):
        TrainConfig(flow_depth_jitter=0.5)
    with pytest.raises(InputError, match="cnn.input: flow"):
        build_dataset([SplitConfig(root=str(tmp_path))], model_config("small"), TrainConfig(flow_depth_jitter=2.0),
                      train=True)
