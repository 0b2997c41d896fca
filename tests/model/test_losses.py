import dataclasses
import math

import pytest
import torch

from xvo import fisher
from xvo.geometry import euler_to_rotation
from xvo.model import LossConfig, XVOOutput, xvo_loss
from xvo.model.losses import dice_loss, log_step_loss, stft_magnitude, vo_loss

B, H, W, L = 3, 6, 8, 400


def make_out(dtype=torch.float64, aux=("audio", "seg", "flow", "depth"), seed=0, unit="deg"):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=dtype).requires_grad_()  # noqa: E731
    return XVOOutput(
        pose=r(B, 6), fisher=r(B, 3, 3), euler_unit=unit,
        audio=r(B, 2, L) if "audio" in aux else None,
        seg=torch.rand(B, 2, H, W, generator=g, dtype=dtype).requires_grad_() if "seg" in aux else None,
        flow=r(B, 2, H, W) if "flow" in aux else None,
        depth=r(B, 2, H, W) if "depth" in aux else None,
    )


def make_batch(dtype=torch.float64, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {
        "translation": torch.randn(B, 3, generator=g, dtype=dtype),
        "euler": torch.randn(B, 3, generator=g, dtype=dtype) * 3,
        "audio": torch.rand(B, 2, L, generator=g, dtype=dtype) * 2 - 1,
        "seg": (torch.rand(B, 2, H, W, generator=g) > 0.7).to(dtype),
        "flow": torch.randn(B, 2, H, W, generator=g, dtype=dtype),
        "depth": torch.rand(B, 2, H, W, generator=g, dtype=dtype) * 50 + 1,
    }


CFG = LossConfig(stft_n_fft=64, stft_hop=16)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_total_is_weighted_sum_and_backward_finite(dtype):
    out, batch = make_out(dtype), make_batch(dtype)
    t = xvo_loss(out, batch, CFG)
    assert set(t) == {"vo", "step", "unc", "unc_t", "audio", "audio_mse", "audio_stft", "seg", "flow", "depth", "total"}
    expect = (t["vo"] + CFG.lambda_u * t["unc"] + CFG.lambda_a * t["audio"] + CFG.lambda_s * t["seg"]
              + CFG.lambda_f * t["flow"] + CFG.lambda_d * t["depth"])
    torch.testing.assert_close(t["total"], expect)
    torch.testing.assert_close(t["audio"], t["audio_mse"] + CFG.stft_weight * t["audio_stft"])
    t["total"].backward()
    for x in (out.pose, out.fisher, out.audio, out.seg, out.flow, out.depth):
        assert x.grad is not None and torch.isfinite(x.grad).all()


def test_teacher_terms_only():
    t = xvo_loss(make_out(aux=()), make_batch(), CFG)
    assert set(t) == {"vo", "step", "unc", "unc_t", "total"}


def test_vo_term_by_hand_mean_and_sum():
    pred = torch.tensor([[1.0, 2.0, 3.0, 10.0, 0.0, -1.0]])
    t, e = torch.zeros(1, 3), torch.tensor([[8.0, 0.0, 0.0]])
    sq = torch.tensor([1.0 + 4 + 9, 4.0 + 0 + 1])
    cfg = LossConfig(lambda_theta=2.0)
    assert vo_loss(pred, t, e, cfg).item() == pytest.approx((sq[0] + 2 * sq[1]) / 6)
    cfg.vo_reduction = "sum"
    assert vo_loss(pred, t, e, cfg).item() == pytest.approx(sq[0] + 2 * sq[1])


def test_vo_in_radians_converts_degree_labels():
    pred = torch.tensor([[0.0, 0.0, 0.0, math.pi / 2, 0.0, 0.0]])
    labels = torch.zeros(1, 3), torch.tensor([[90.0, 0.0, 0.0]])
    assert vo_loss(pred, *labels, LossConfig(), euler_unit="rad").item() == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("batch_size", [1, 4])
def test_log_step_by_hand(dtype, batch_size):
    g = torch.Generator().manual_seed(batch_size)
    t = torch.randn(batch_size, 3, generator=g, dtype=dtype)
    pred = torch.randn(batch_size, 3, generator=g, dtype=dtype)
    expect = torch.log((pred.norm(dim=1) + 0.1) / (t.norm(dim=1) + 0.1)) ** 2
    torch.testing.assert_close(log_step_loss(pred, t, eps=0.1), expect)
    assert log_step_loss(t, t, eps=0.1).abs().max() < 1e-6  # the direction does not count
    torch.testing.assert_close(log_step_loss(-t, t, eps=0.1), torch.zeros(batch_size, dtype=dtype), atol=1e-6, rtol=0)


def test_log_step_is_relative_to_the_step():
    """The same 0.1 m costs a creeping pair (0.25 m) several times what it costs a cruising one (1.5 m)."""
    fwd = torch.tensor([[0.0, 0.0, 1.0]])
    creep, cruise = log_step_loss(0.35 * fwd, 0.25 * fwd, 0.1), log_step_loss(1.6 * fwd, 1.5 * fwd, 0.1)
    assert creep.item() > 10 * cruise.item()
    # The same 20 % at 2 m and at 20 m (both far above eps) cost about the same.
    assert log_step_loss(2.4 * fwd, 2 * fwd, 0.1).item() == pytest.approx(log_step_loss(24 * fwd, 20 * fwd, 0.1).item(), rel=0.1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_regression_log_step_still_prediction_has_finite_gradient(dtype):
    """A prediction of exactly no motion (a still pair's target) must not make the norm's gradient NaN."""
    pred = torch.zeros(2, 3, dtype=dtype, requires_grad=True)
    loss = log_step_loss(pred, torch.tensor([[0.0, 0.0, 0.5], [0.0, 0.0, 0.0]], dtype=dtype), eps=0.1).sum()
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(pred.grad).all()


def test_lambda_step_weighs_the_step_term_into_the_total():
    out, batch = make_out(aux=()), make_batch()
    off = xvo_loss(out, batch, CFG)
    on = xvo_loss(out, batch, LossConfig(stft_n_fft=64, stft_hop=16, lambda_step=0.5))
    expect = log_step_loss(out.pose[:, :3], batch["translation"], CFG.step_eps).mean()
    torch.testing.assert_close(off["step"], expect)  # reported even when it does not count
    torch.testing.assert_close(off["total"], off["vo"] + CFG.lambda_u * off["unc"])
    torch.testing.assert_close(on["total"], off["total"] + 0.5 * expect)
    on["total"].backward()
    assert torch.isfinite(out.pose.grad).all()


def test_unc_is_fisher_nll_of_label_rotation():
    out, batch = make_out(), make_batch()
    R = euler_to_rotation(batch["euler"], degrees=True)
    expect = fisher.nll(out.fisher, R, rho=CFG.rho).mean()
    torch.testing.assert_close(xvo_loss(out, batch, CFG)["unc"], expect)


def test_regression_invalid_pose_rows_hold_nan():
    """Masked rows may carry NaN labels: they must not change the loss nor poison the gradient."""
    batch = make_batch()
    batch["translation"][2] = float("nan")
    batch["euler"][2] = float("nan")
    batch["pose_valid"] = torch.tensor([True, True, False])
    out2 = make_out(aux=())
    t = xvo_loss(out2, batch, CFG)
    out3 = XVOOutput(pose=out2.pose[:2], fisher=out2.fisher[:2])
    ref = xvo_loss(out3, {k: batch[k][:2] for k in ("translation", "euler")}, CFG)
    torch.testing.assert_close(t["vo"], ref["vo"])
    torch.testing.assert_close(t["unc"], ref["unc"])
    torch.testing.assert_close(t["step"], ref["step"])
    t["total"].backward()
    assert torch.isfinite(out2.pose.grad).all() and torch.isfinite(out2.fisher.grad).all()
    assert torch.all(out2.pose.grad[2] == 0)


def test_missing_audio_is_masked_not_a_sentinel():
    out, batch = make_out(), make_batch()
    batch["audio_valid"] = torch.tensor([True, False, True])
    a = xvo_loss(out, batch, CFG)["audio"]
    batch["audio"][1] = 123.0  # garbage where there is no audio
    assert xvo_loss(out, batch, CFG)["audio"].item() == pytest.approx(a.item())
    mse = ((out.audio - batch["audio"]) ** 2).mean((1, 2))[[0, 2]].mean()
    assert xvo_loss(out, batch, CFG)["audio_mse"].item() == pytest.approx(mse.item())


def test_absent_labels_contribute_zero():
    out = make_out()
    t = xvo_loss(out, {"translation": torch.zeros(B, 3, dtype=torch.float64), "euler": torch.zeros(B, 3, dtype=torch.float64)}, CFG)
    for k in ("audio", "seg", "flow", "depth"):
        assert t[k].item() == 0.0
    t = xvo_loss(out, {"seg": make_batch()["seg"]}, CFG)
    assert t["vo"].item() == 0.0 and t["seg"].item() > 0


def test_dense_per_pixel_masks():
    out, batch = make_out(), make_batch()
    valid = torch.zeros(B, 1, H, W)
    valid[..., :4] = 1
    batch["flow_valid"] = valid
    batch["flow"][..., 4:] = float("nan")
    batch["depth"][..., 4:] = 0.0  # KITTI "no depth"
    t = xvo_loss(out, batch, CFG)
    f = ((out.flow - batch["flow"]) ** 2)[..., :4].mean()
    d = ((out.depth - torch.log(batch["depth"])) ** 2)[..., :4].mean()
    assert t["flow"].item() == pytest.approx(f.item())
    assert t["depth"].item() == pytest.approx(d.item())
    t["total"].backward()
    assert torch.isfinite(out.flow.grad).all() and torch.all(out.flow.grad[..., 4:] == 0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dice_values(dtype):
    s = (torch.rand(2, 2, 5, 5) > 0.5).to(dtype)
    ones = torch.ones_like(s)
    assert torch.allclose(dice_loss(s, s, ones, smooth=0.0), torch.zeros(2, dtype=dtype))
    assert torch.allclose(dice_loss(1 - s, s, ones, smooth=0.0), torch.ones(2, dtype=dtype))
    empty = torch.zeros_like(s)
    assert torch.allclose(dice_loss(empty, empty, ones), torch.zeros(2, dtype=dtype))  # smoothing: empty = perfect
    p = torch.full_like(s, 0.5)
    expect = 1 - 2 * (0.5 * s).sum((1, 2, 3)) / (s.sum((1, 2, 3)) + 0.25 * 50)
    torch.testing.assert_close(dice_loss(p, s, ones, smooth=0.0), expect)


def test_seg_unknown_pixels_ignored():
    out, batch = make_out(), make_batch()
    v = torch.ones(B, 2, H, W)
    v[..., 0] = 0
    batch["seg_valid"] = v
    a = xvo_loss(out, batch, CFG)["seg"]
    batch["seg"][..., 0] = 1 - batch["seg"][..., 0]
    assert xvo_loss(out, batch, CFG)["seg"].item() == pytest.approx(a.item())


def test_stft_term_zero_for_identical_and_phase_invariant():
    t = torch.arange(2048, dtype=torch.float64) / 44100
    a = torch.sin(2 * math.pi * 1000 * t).view(1, 1, -1).repeat(1, 2, 1)
    b = torch.sin(2 * math.pi * 1000 * t + 1.0).view(1, 1, -1).repeat(1, 2, 1)
    ma, mb = stft_magnitude(a, 512, 128), stft_magnitude(b, 512, 128)
    inner = slice(2, -2)  # frames away from the padded ends
    rel = (ma - mb)[..., inner].abs().max() / ma.max()
    assert rel < 0.02  # magnitude ignores the phase shift
    assert ((a - b) ** 2).mean() > 0.4  # while the waveform MSE (1 - cos 1 = 0.46) does not


def test_shape_mismatch_is_explained():
    out, batch = make_out(), make_batch()
    batch["flow"] = batch["flow"][..., :4]
    with pytest.raises(ValueError, match="resize dense labels"):
        xvo_loss(out, batch, CFG)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_translation_valid_drops_only_the_translation_of_its_pairs(dtype):
    """A pair with ``translation_valid`` False (a crop that teaches rotation only) gives no gradient
    to its translation and the full one to its rotation; all True is the same as no mask."""
    batch = make_batch(dtype)
    plain, all_true = make_out(dtype, aux=()), make_out(dtype, aux=())
    torch.testing.assert_close(xvo_loss(plain, batch, CFG)["vo"],
                               xvo_loss(all_true, {**batch, "translation_valid": torch.ones(B, dtype=torch.bool)}, CFG)["vo"])
    out = make_out(dtype, aux=())
    keep = torch.tensor([True, False, True])
    terms = xvo_loss(out, {**batch, "translation_valid": keep}, dataclasses.replace(CFG, lambda_step=1.0))
    terms["total"].backward()
    g = out.pose.grad
    assert torch.all(g[1, :3] == 0) and torch.all(g[1, 3:] != 0)
    assert torch.all(g[0] != 0) and torch.all(g[2] != 0)
    # the step term averages over the pairs whose translation counts
    by_hand = log_step_loss(out.pose[keep, :3], batch["translation"][keep], CFG.step_eps).mean()
    torch.testing.assert_close(terms["step"], by_hand)
