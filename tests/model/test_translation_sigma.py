"""The translation's own uncertainty (``head.translation_sigma``): its NLL, its gradients, how it
reaches predictions and files, and that a head fitted with it ranks translation errors."""

import math

import numpy as np
import pytest
import torch
from scipy.stats import spearmanr

from xvo.infer import predict_frames, write_prediction
from xvo.model import LossConfig, XVOOutput, build_model, model_config, xvo_loss
from xvo.model.config import HeadConfig
from xvo.model.heads import LOG_SIGMA_RANGE, VOHead
from xvo.model.losses import translation_nll
from xvo.model.network import mirror_average

SIGMA = ["head.translation_sigma=true"]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("batch", [1, 5])
def test_translation_nll_is_least_at_the_error_over_root_three(dtype, batch):
    g = torch.Generator().manual_seed(batch)
    target = torch.randn(batch, 3, generator=g, dtype=dtype)
    pred = torch.zeros(batch, 3, dtype=dtype)
    best = 0.5 * torch.log(target.pow(2).sum(1) / 3)
    log_sigma = best.clone().requires_grad_()
    translation_nll(log_sigma, pred, target).sum().backward()
    torch.testing.assert_close(log_sigma.grad, torch.zeros_like(best), atol=1e-5, rtol=0)
    for shift in (-0.3, 0.3):
        assert bool((translation_nll(best + shift, pred, target) > translation_nll(best, pred, target)).all())


def test_translation_nll_gradcheck():
    g = torch.Generator().manual_seed(0)
    args = (torch.randn(4, generator=g, dtype=torch.float64).requires_grad_(),
            torch.randn(4, 3, generator=g, dtype=torch.float64).requires_grad_(),
            torch.randn(4, 3, generator=g, dtype=torch.float64))
    assert torch.autograd.gradcheck(translation_nll, args)


def _output(log_sigma: torch.Tensor | None) -> XVOOutput:
    g = torch.Generator().manual_seed(3)
    return XVOOutput(pose=torch.randn(4, 6, generator=g, dtype=torch.float64).requires_grad_(),
                     fisher=torch.randn(4, 3, 3, generator=g, dtype=torch.float64), translation_log_sigma=log_sigma)


def test_the_translation_nll_trains_sigma_and_leaves_the_pose_alone():
    batch = {"translation": torch.randn(4, 3, dtype=torch.float64), "euler": torch.randn(4, 3, dtype=torch.float64)}
    log_sigma = torch.zeros(4, dtype=torch.float64, requires_grad=True)
    out = _output(log_sigma)
    terms = xvo_loss(out, batch, LossConfig())
    pose_grad, sigma_grad = torch.autograd.grad(terms["unc_t"], (out.pose, log_sigma), allow_unused=True)
    assert pose_grad is None  # the error is detached: no pull towards easy pairs
    assert float(sigma_grad.abs().max()) > 0.0
    torch.testing.assert_close(terms["total"], terms["vo"] + 0.1 * terms["unc"] + 0.1 * terms["unc_t"])


def test_without_a_sigma_output_the_term_is_zero():
    batch = {"translation": torch.randn(4, 3, dtype=torch.float64), "euler": torch.randn(4, 3, dtype=torch.float64)}
    assert float(xvo_loss(_output(None), batch, LossConfig())["unc_t"]) == 0.0


def test_a_pose_label_marked_invalid_does_not_train_sigma():
    batch = {"translation": torch.randn(4, 3, dtype=torch.float64), "euler": torch.randn(4, 3, dtype=torch.float64),
             "pose_valid": torch.tensor([1.0, 0.0, 1.0, 0.0])}
    log_sigma = torch.zeros(4, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(xvo_loss(_output(log_sigma), batch, LossConfig())["unc_t"], log_sigma)
    assert grad[1] == 0 and grad[3] == 0 and grad[0] != 0


def test_the_head_bounds_sigma():
    head = VOHead(HeadConfig(hidden=8, translation_sigma=True), 4)
    with torch.no_grad():
        head.log_sigma.bias.fill_(100.0)
    assert float(head(torch.randn(2, 4))[2].max()) == pytest.approx(LOG_SIGMA_RANGE[1])
    assert VOHead(HeadConfig(hidden=8), 4)(torch.randn(2, 4))[2] is None


def test_a_head_fitted_with_the_nll_ranks_the_translation_errors():
    """Pairs whose feature says "hard" carry four times the label noise: sigma must learn it."""
    torch.manual_seed(0)
    n = 512
    hard = torch.rand(n) < 0.5
    feats = torch.randn(n, 8)
    feats[:, 0] = hard.float() * 2 - 1
    noise = torch.where(hard, 0.4, 0.1)[:, None] * torch.randn(n, 3)
    labels = {"translation": torch.tensor([0.0, 0.0, 1.0]).expand(n, 3) + noise, "euler": torch.zeros(n, 3)}
    head = VOHead(HeadConfig(hidden=32, activation="gelu", norm="layer", translation_sigma=True), 8)
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    for _ in range(300):
        pose, A, log_sigma = head(feats)
        loss = xvo_loss(XVOOutput(pose=pose, fisher=A, translation_log_sigma=log_sigma), labels, LossConfig())["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pose, _, log_sigma = head(feats)
    err = (pose[:, :3] - labels["translation"]).norm(dim=1)
    assert spearmanr(log_sigma.numpy(), err.numpy()).statistic > 0.3
    # and its size: about 0.4 and 0.1 m
    assert float(log_sigma[hard].exp().median()) == pytest.approx(0.4, rel=0.3)
    assert float(log_sigma[~hard].exp().median()) == pytest.approx(0.1, rel=0.3)


@pytest.fixture(scope="module")
def sigma_model():
    torch.manual_seed(0)
    return build_model(model_config("plain-cnn", overrides=["input_size=[48,80]", *SIGMA])).eval()


def _frames(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (60, 100, 3), dtype=np.uint8) for _ in range(n)]


def test_predictions_and_the_uncertainty_file_carry_sigma(sigma_model, tmp_path):
    pred = predict_frames(sigma_model, _frames(5), batch_size=2, precision="float32")
    assert pred.translation_sigma.shape == (4,)
    assert bool(((pred.translation_sigma > 1e-3) & (pred.translation_sigma < 20)).all())
    pairs = sigma_model.predict_pairs(np.stack(_frames(5)[:-1]), np.stack(_frames(5)[1:]))
    np.testing.assert_allclose(pairs.translation_sigma, pred.translation_sigma, rtol=1e-5)
    paths = write_prediction(pred, tmp_path, plot=False)
    header, *rows = paths["uncertainty"].read_text().splitlines()
    assert header.endswith(",sigma_t_m") and len(rows) == 4
    np.testing.assert_allclose([float(r.split(",")[-1]) for r in rows], pred.translation_sigma, atol=1e-6)


def test_a_model_without_sigma_writes_no_sigma_column(tmp_path):
    torch.manual_seed(0)
    net = build_model(model_config("plain-cnn", overrides=["input_size=[48,80]"])).eval()
    pred = predict_frames(net, _frames(3), precision="float32")
    assert pred.translation_sigma is None
    header = write_prediction(pred, tmp_path, plot=False)["uncertainty"].read_text().splitlines()[0]
    assert "sigma" not in header


def test_live_odometry_reports_sigma(sigma_model):
    from xvo.stream import Odometry

    with Odometry(sigma_model, "float32") as odo:
        steps = [odo.push(f) for f in _frames(3)]
    assert steps[0].translation_sigma is None
    assert all(math.isfinite(s.translation_sigma) and s.translation_sigma > 0 for s in steps[1:])


def test_mirror_average_averages_sigma():
    A = np.eye(3)[None] * 4.0
    a = {"pose6": np.zeros((1, 6)), "fisher": A, "translation_sigma": np.array([0.2])}
    m = {"pose6": np.zeros((1, 6)), "fisher": A, "translation_sigma": np.array([0.4])}
    np.testing.assert_allclose(mirror_average(a, m)["translation_sigma"], [0.3])
