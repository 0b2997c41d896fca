"""xvo.fisher sampler, checked against the normaliser (moments, ML fit, rotation covariance)."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.spatial.transform import Rotation

from xvo import fisher as mf
from xvo.geometry import quaternion_to_rotation, rotation_to_quaternion

N_SAMPLES = 20_000


def _rot(seed: int) -> torch.Tensor:
    return torch.as_tensor(Rotation.random(random_state=seed).as_matrix(), dtype=torch.float64)


def _matrix(s, seed: int) -> torch.Tensor:
    return _rot(seed) @ torch.diag(torch.tensor(s, dtype=torch.float64)) @ _rot(seed + 100).T


CASES = [[0.0, 0.0, 0.0], [1.0, 0.5, 0.2], [4.0, 3.0, -2.0], [20.0, 20.0, 20.0], [60.0, 25.0, 5.0],
         [300.0, 200.0, 150.0], [30.0, 0.0, 0.0], [12.0, 12.0, -12.0]]


def test_bingham_exponent_identity():
    # tr(diag(s) R(q)) = q^T diag(lam) q with lam = (s1-s2-s3, s2-s1-s3, s3-s1-s2, s1+s2+s3), q = (x, y, z, w)
    gen = torch.Generator().manual_seed(0)
    s = torch.tensor([5.0, 2.0, -1.0], dtype=torch.float64)
    q = torch.randn(50, 4, dtype=torch.float64, generator=gen)
    q = q / q.norm(dim=-1, keepdim=True)
    lam = torch.stack([s[0] - s[1] - s[2], s[1] - s[0] - s[2], s[2] - s[0] - s[1], s.sum()])
    lhs = (torch.diag(s) * quaternion_to_rotation(q)).sum((-2, -1))
    torch.testing.assert_close(lhs, (q * q * lam).sum(-1))


@pytest.mark.parametrize("s", CASES)
def test_sampler_mean_of_sufficient_statistic(s):
    # E[tr(A^T R)] = sum_k s_k d log c / d s_k; the sample mean must agree within 3 standard errors
    A = _matrix(s, seed=len(str(s)))[None]
    R = mf.sample(A, N_SAMPLES, generator=torch.Generator().manual_seed(11))[0]
    assert R.shape == (N_SAMPLES, 3, 3)
    stat = (A[0] * R).sum((-2, -1))
    sv = torch.tensor([s], dtype=torch.float64)
    expect = float((sv * mf.grad_log_normalizer(sv)).sum())
    se = float(stat.std()) / math.sqrt(N_SAMPLES)
    if max(s) == 0:
        assert float(stat.abs().max()) == 0.0
    else:
        assert abs(float(stat.mean()) - expect) < 3 * se, (float(stat.mean()), expect, se)


@pytest.mark.parametrize("s", [[4.0, 3.0, -2.0], [60.0, 25.0, 5.0], [20.0, 20.0, 20.0]])
def test_sampler_mean_rotation(s):
    # E[R] = U diag(grad log c) V^T, entry by entry within 4 standard errors
    A = _matrix(s, seed=3)[None]
    R = mf.sample(A, N_SAMPLES, generator=torch.Generator().manual_seed(5))[0]
    se = R.std(0) / math.sqrt(N_SAMPLES)
    assert ((R.mean(0) - mf.mean_rotation(A)[0]).abs() <= 4 * se + 1e-12).all()


def test_samples_are_rotations_and_shapes():
    A = torch.stack([_matrix([8.0, 3.0, 1.0], 1), _matrix([0.5, 0.1, -0.1], 2)]).reshape(2, 1, 3, 3).float()
    R = mf.sample(A, 64, generator=torch.Generator().manual_seed(0))
    assert R.shape == (2, 1, 64, 3, 3) and R.dtype == torch.float32
    eye = torch.eye(3).expand(2, 1, 64, 3, 3)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(2, 1, 64), atol=1e-5, rtol=0)
    assert mf.sample(A, 0).shape == (2, 1, 0, 3, 3)


def test_sampler_is_reproducible_with_a_generator():
    A = _matrix([10.0, 5.0, 2.0], 4)[None]
    a = mf.sample(A, 100, generator=torch.Generator().manual_seed(42))
    b = mf.sample(A, 100, generator=torch.Generator().manual_seed(42))
    c = mf.sample(A, 100, generator=torch.Generator().manual_seed(43))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_uniform_samples_have_haar_moments():
    R = mf.sample(torch.zeros(1, 3, 3, dtype=torch.float64), N_SAMPLES, generator=torch.Generator().manual_seed(2))[0]
    # Haar: E[R] = 0, E[R_ij^2] = 1/3
    assert R.mean(0).abs().max() < 4 / math.sqrt(3 * N_SAMPLES)
    assert ((R**2).mean(0) - 1 / 3).abs().max() < 0.02


@pytest.mark.parametrize("s", [[15.0, 8.0, 2.0], [40.0, 40.0, 35.0], [3.0, 1.0, -0.5]])
def test_maximum_likelihood_fit_recovers_s(s):
    A_true = _matrix(s, seed=9)
    R = mf.sample(A_true[None], N_SAMPLES, generator=torch.Generator().manual_seed(8))[0]
    R_bar = R.mean(0, keepdim=True)  # mean nll (rho = 1) = -tr(A^T R_bar) + log c(A)
    A = (0.1 * torch.eye(3, dtype=torch.float64))[None].requires_grad_(True)
    opt = torch.optim.LBFGS([A], lr=1.0, max_iter=200, tolerance_grad=1e-12, tolerance_change=1e-14,
                            line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = mf.nll(A, R_bar, rho=1.0).sum()
        loss.backward()
        return loss

    for _ in range(3):
        opt.step(closure)
    _, s_fit, _ = mf.proper_svd(A.detach())
    s_true = torch.tensor(s, dtype=torch.float64)
    # within 5 % of the scale of s: a small s3 has a standard error of ~0.15 at 20,000 samples
    # (measured over seeds: the fit is unbiased), so 5 % of s3 itself is not a fair bar
    assert ((s_fit[0] - s_true).abs() / s_true.abs().max() < 0.05).all(), s_fit
    angle = torch.arccos(((mf.mode(A.detach())[0].T @ mf.mode(A_true[None])[0]).trace() - 1).clamp(-2, 2) / 2)
    assert float(angle) < math.radians(2.0)


@pytest.mark.parametrize("s", [[25.0, 20.0, 18.0], [80.0, 10.0, 3.0], [2.0, 1.0, 0.0], [0.0, 0.0, 0.0], [10.0, 9.0, -8.0]])
def test_rotation_covariance_matches_samples(s):
    A = _matrix(s, seed=6)[None]
    R = mf.sample(A, N_SAMPLES, generator=torch.Generator().manual_seed(4))[0]
    err = mf.mode(A)[0].T @ R  # error in the frame of the mode
    w = 2.0 * rotation_to_quaternion(err)[:, :3]
    emp = w.T @ w / N_SAMPLES
    cov = mf.rotation_covariance(A)[0]
    # standard error of each second moment from the samples themselves
    prod = w[:, :, None] * w[:, None, :]
    se = prod.std(0) / math.sqrt(N_SAMPLES)
    assert ((emp - cov).abs() <= 4 * se + 1e-9).all(), (emp, cov)
    torch.testing.assert_close(cov, cov.T)
    spread = mf.axis_spread(A, degrees=False)[0]
    torch.testing.assert_close(spread, torch.sqrt(torch.diagonal(cov)))


def test_rotation_covariance_limits():
    s = torch.tensor([[500.0, 400.0, 300.0]], dtype=torch.float64)
    var = torch.diagonal(mf.rotation_covariance(torch.diag_embed(s)), dim1=-2, dim2=-1)[0]
    lam = torch.tensor([700.0, 800.0, 900.0], dtype=torch.float64)  # s_i + s_j for each axis
    torch.testing.assert_close(var, 1 / lam, rtol=3e-3, atol=0)
    uniform = mf.rotation_covariance(torch.zeros(1, 3, 3, dtype=torch.float64))[0]
    torch.testing.assert_close(uniform, torch.eye(3, dtype=torch.float64))
    # at the threshold the spread is about 9 degrees per axis
    at_tau = mf.axis_spread(20.559122 * torch.eye(3, dtype=torch.float64)[None])[0]
    assert ((at_tau - 9.0).abs() < 0.1).all(), at_tau
    assert mf.axis_spread(torch.eye(3)[None]).dtype == torch.float32


def test_sample_rejects_bad_arguments():
    with pytest.raises(ValueError, match=">= 0"):
        mf.sample(torch.zeros(1, 3, 3), -1)
    with pytest.raises(ValueError, match=r"\(B, 3, 3\)"):
        mf.sample(torch.zeros(3, 3, 2), 4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_sampler_on_cuda():
    A = _matrix([20.0, 10.0, 5.0], 1)[None].cuda()
    R = mf.sample(A, N_SAMPLES, generator=torch.Generator(device="cuda").manual_seed(0))[0]
    stat = (A[0] * R).sum((-2, -1))
    s = torch.tensor([[20.0, 10.0, 5.0]], dtype=torch.float64)
    expect = float((s * mf.grad_log_normalizer(s)).sum())
    assert abs(float(stat.mean()) - expect) < 3 * float(stat.std()) / math.sqrt(N_SAMPLES)
