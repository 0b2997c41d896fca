"""Frame-feature reuse: a sequence of N frames computes N stage-1 pyramids, not 2 (N - 1),
with outputs equal to pairwise inference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xvo.infer import predict_frames
from xvo.model import XVO, build_model, model_config

from .released_fixture import NARROW


def _frames(n, h=40, w=64, seed=0):
    rng = np.random.default_rng(seed)  # independent random frames: every pair's input differs
    return list(rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8))


class PyramidCounter:
    """Counts the frames that go through the stage-1 pyramid (the batch rows of its calls)."""

    def __init__(self, net: XVO):
        self.frames = 0
        self._hook = net.encoder.stage1.pyramid.register_forward_hook(self._count)

    def _count(self, module, inputs, output) -> None:
        self.frames += inputs[0].shape[0]

    def close(self) -> None:
        self._hook.remove()


CONFIGS = {
    "one-stage": ("small", ["encoder.stages=1"]),
    "two-stage": ("small", ["encoder.stages=2"]),
    "early-fusion": ("small", ["pair_stem=[16,32]"]),  # the pair branch sees whole pairs, the pyramid is still reused
    # the released encoder (imported checkpoints), narrow: its stage 2 reads every stage-1 level
    "released": ("released", [*NARROW, "transformer.patch=[3,4]"]),
}


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def net(request) -> XVO:
    torch.manual_seed(0)
    preset, overrides = CONFIGS[request.param]
    return build_model(model_config(preset, overrides=["input_size=[48,80]", *overrides])).eval()


@pytest.mark.parametrize("batch", [1, 3])
def test_sequence_computes_each_frame_pyramid_once(net, batch):
    frames = _frames(7)
    counter = PyramidCounter(net)
    try:
        pred = predict_frames(net, frames, batch_size=batch)
        assert counter.frames == 7  # N pyramids for N frames
        counter.frames = 0
        pairwise = net.predict_pairs(frames[:-1], frames[1:], batch_size=batch)
        assert counter.frames == 12  # what pairwise inference computes: 2 (N - 1)
    finally:
        counter.close()
    assert np.ptp(pairwise.translation, axis=0).min() > 1e-6  # the pairs' outputs differ: the input matters
    np.testing.assert_allclose(pred.relative, pairwise.pose, atol=1e-5)
    np.testing.assert_allclose(pred.fisher, pairwise.fisher, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(pred.entropy, pairwise.entropy, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(pred.spread, pairwise.spread, rtol=1e-4, atol=1e-5)


def test_forward_pyramids_equals_forward(net):
    x = torch.rand(3, 6, 48, 80, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = net(x, aux=False)
        got = net.forward_pyramids(x[:, :3], x[:, 3:], net.frame_pyramid(x[:, :3]), net.frame_pyramid(x[:, 3:]),
                                   aux=False)
    torch.testing.assert_close(got.pose, ref.pose, rtol=0, atol=0)
    torch.testing.assert_close(got.fisher, ref.fisher, rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"expected frames \(F, 3, 48, 80\)"):
        net.frame_pyramid(x)


def test_a_model_without_the_flow_encoder_runs_on_whole_pairs():
    torch.manual_seed(0)
    peer = build_model(model_config("plain-cnn")).eval()
    assert not peer.reuses_frame_features
    frames = _frames(5, 50, 70, seed=3)
    pred = predict_frames(peer, frames, batch_size=2)
    pairwise = peer.predict_pairs(frames[:-1], frames[1:])
    assert np.ptp(pairwise.translation, axis=0).min() > 1e-7
    np.testing.assert_allclose(pred.relative, pairwise.pose, atol=1e-5)
    np.testing.assert_allclose(pred.entropy, pairwise.entropy, rtol=1e-4, atol=1e-5)


def test_channels_last_path_is_the_same_computation(net):
    from xvo.model.correlation import correlation
    from xvo.model.runtime import channels_last_weights, to_channels_last

    g = torch.Generator().manual_seed(2)
    f1, f2 = torch.randn(2, 8, 9, 13, generator=g), torch.randn(2, 8, 9, 13, generator=g)
    ref = correlation(f1, f2, 2)
    got = correlation(to_channels_last(f1), to_channels_last(f2), 2)
    assert got.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-6)  # the channel sums in another order

    conv = net.encoder.stage1.pyramid.levels[0][0][0]
    weight, before = conv.weight, conv.weight.detach().clone()
    x = torch.rand(2, 6, 48, 80, generator=g)
    with torch.no_grad():
        plain = net(x, aux=False).pose
        with channels_last_weights(net):
            assert conv.weight.is_contiguous(memory_format=torch.channels_last) and not conv.weight.is_contiguous()
            fast = net(to_channels_last(x), aux=False).pose
    assert conv.weight is weight and conv.weight.is_contiguous()  # restored, the same parameter object
    torch.testing.assert_close(conv.weight.detach(), before, rtol=0, atol=0)
    torch.testing.assert_close(fast, plain, rtol=1e-5, atol=1e-5)
    assert (plain[0] - plain[1]).abs().max() > 1e-6
