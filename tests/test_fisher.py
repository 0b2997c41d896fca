"""xvo.fisher: the normaliser, its gradient, the entropy, the proper SVD and the loss."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
import torch
from scipy import integrate, optimize, special
from scipy.spatial.transform import Rotation

from realdata import shared_file
from xvo import fisher as mf
from xvo.geometry import project_to_so3

DTYPES = [torch.float32, torch.float64]


def _rotations(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    return torch.as_tensor(Rotation.random(n, random_state=seed).as_matrix(), dtype=dtype)


def _quad_reference(s) -> tuple[float, np.ndarray, float]:
    """log c, grad, H by adaptive quadrature of the spec's three representations (one per k,
    gradient 1 - T_k/Z_k): independent of the module's single-integrand formulas."""
    s = np.asarray(s, dtype=np.float64)
    zs, ts = [], []
    for k in range(3):
        i, j = sorted((q for q in range(3) if q != k), key=lambda q: -s[q])
        si, sj, sk = s[i], s[j], s[k]

        def g(t, si=si, sj=sj, sk=sk):
            return special.i0e((si - sj) * t / 2) * special.i0e((si + sj) * (2 - t) / 2) * np.exp(-(sj + sk) * t)

        pts = [p for p in (1 / (s[0] + s[1] + 1e-300), 0.25, 1.0, 1.75) if 0 < p < 2]
        kw = dict(points=pts, epsabs=0, epsrel=1e-13, limit=400)
        zs.append(integrate.quad(g, 0, 2, **kw)[0] / 2)
        ts.append(integrate.quad(lambda t: t * g(t), 0, 2, **kw)[0] / 2)
    zs, ts = np.array(zs), np.array(ts)
    log_z = math.log(zs[0])
    return s.sum() + log_z, 1 - ts / zs, log_z + float((s * ts / zs).sum())


def _proper(s: np.ndarray) -> np.ndarray:
    v = np.sort(np.abs(s))[::-1].copy()
    v[2] *= np.prod(np.sign(s) + (s == 0))
    return v


# ----------------------------------------------------------------------------- reference values


@pytest.fixture(scope="module")
def fisher_vectors() -> dict:
    return json.loads(shared_file("fisher_vectors.json").read_text())


def test_reference_vectors_float64(fisher_vectors):
    cases = fisher_vectors["cases"]
    s = torch.tensor([c["s"] for c in cases], dtype=torch.float64, requires_grad=True)
    lc = mf.log_normalizer(s)
    lc.sum().backward()
    ref_lc = torch.tensor([c["log_c"] for c in cases], dtype=torch.float64)
    rel = (lc.detach() - ref_lc).abs() / ref_lc.abs().clamp(min=1.0)
    assert rel.max() < 1e-10
    ref_h = torch.tensor([c["entropy"] for c in cases], dtype=torch.float64)
    assert (mf.entropy_from_singular_values(s.detach()) - ref_h).abs().max() < 1e-9
    ref_g = torch.tensor([c["grad_log_c"] for c in cases], dtype=torch.float64)
    assert (s.grad - ref_g).abs().max() < 1e-9
    assert (mf.grad_log_normalizer(s.detach()) - ref_g).abs().max() < 1e-9


def test_reference_vectors_float32(fisher_vectors):
    cases = fisher_vectors["cases"]
    s = torch.tensor([c["s"] for c in cases], dtype=torch.float32, requires_grad=True)
    lc = mf.log_normalizer(s)
    lc.sum().backward()
    assert lc.dtype == torch.float32 and s.grad.dtype == torch.float32
    ref_lc = torch.tensor([c["log_c"] for c in cases], dtype=torch.float64)
    assert ((lc.double() - ref_lc).abs() / ref_lc.abs().clamp(min=1.0)).max() < 1e-5
    ref_h = torch.tensor([c["entropy"] for c in cases], dtype=torch.float64)
    assert (mf.entropy_from_singular_values(s.detach()).double() - ref_h).abs().max() < 1e-5
    ref_g = torch.tensor([c["grad_log_c"] for c in cases], dtype=torch.float64)
    assert (s.grad.double() - ref_g).abs().max() < 1e-5


@pytest.mark.parametrize(
    "s",
    [[0.3, 0.2, 0.1], [2.0, 1.0, 0.5], [7.0, 3.0, -2.0], [30.0, 10.0, 10.0], [60.0, 59.0, 58.5], [120.0, 5.0, 1.0],
     [40.0, 40.0, -40.0], [90.0, 80.0, -1.0], [15.0, 0.0, 0.0]],
)
def test_matches_independent_quadrature(s):
    ref_lc, ref_g, ref_h = _quad_reference(s)
    st = torch.tensor([s], dtype=torch.float64)
    out = mf._evaluate(st)
    assert abs(float(out["log_c"]) - ref_lc) < 1e-11 * max(1.0, abs(ref_lc))
    assert np.abs(out["grad"][0].numpy() - ref_g).max() < 1e-10
    assert abs(float(out["entropy"]) - ref_h) < 1e-10


def _mp_reference(s, dps: int = 20) -> tuple[float, list[float], float]:
    """The same three representations at `dps` digits with mpmath (for large s, where scipy's
    adaptive quadrature gives up)."""
    mp = pytest.importorskip("mpmath")
    with mp.workdps(dps):
        s = [mp.mpf(v) for v in s]
        m = max(1, math.ceil(math.log(8 * max(float(s[0] + s[1]), 1.0), 4)))
        edges = ([mp.mpf(0)] + [mp.mpf(4) ** -p for p in range(m, 0, -1)] + [mp.mpf(1)]
                 + [2 - mp.mpf(4) ** -p for p in range(1, m + 1)] + [mp.mpf(2)])
        zt = []
        for k in range(3):
            i, j = sorted((q for q in range(3) if q != k), key=lambda q: -s[q])
            a, b, lam = s[i] - s[j], s[i] + s[j], s[j] + s[k]

            def g(t, a=a, b=b, lam=lam):
                return (mp.besseli(0, a * t / 2) * mp.exp(-a * t / 2) * mp.besseli(0, b * (2 - t) / 2)
                        * mp.exp(-b * (2 - t) / 2) * mp.exp(-lam * t))

            zt.append((mp.quad(g, edges) / 2, mp.quad(lambda t, g=g: t * g(t), edges) / 2))
        log_z = mp.log(zt[0][0])
        return (float(sum(s) + log_z), [float(1 - t / z) for z, t in zt],
                float(log_z + sum(s[k] * zt[k][1] / zt[k][0] for k in range(3))))


@pytest.mark.parametrize("s", [[1e4, 1e4, 1e4], [4674.7, 4658.9, -4651.1], [1e4, 1.0, 0.0]])
def test_matches_mpmath_for_large_s(s):
    ref_lc, ref_g, ref_h = _mp_reference(s)
    out = mf._evaluate(torch.tensor([s], dtype=torch.float64))
    assert abs(float(out["log_c"]) - ref_lc) < 1e-13 * abs(ref_lc)
    assert np.abs(out["grad"][0].numpy() - np.array(ref_g)).max() < 1e-12
    assert abs(float(out["entropy"]) - ref_h) < 1e-10


@pytest.mark.parametrize("dtype", DTYPES)
def test_bessel_ratio_across_the_series_switch(dtype):
    # q(x) = 1 - I1(x)/I0(x): direct below the switch, asymptotic series above it
    mp = pytest.importorskip("mpmath")
    xs = [0.0, 1e-3, 0.5, 3.0, 10.0, 19.99, 20.01, 35.0, 49.9, 50.1, 300.0, 1e4, 1e6]
    with mp.workdps(30):
        ref = torch.tensor([0.0 if x == 0 else float(1 - mp.besseli(1, x) / mp.besseli(0, x)) for x in xs],
                           dtype=torch.float64)
    x = torch.tensor(xs, dtype=dtype)
    q = mf._one_minus_bessel_ratio(x, torch.special.i0e(x)).double()
    ref[0] = 1.0  # q(0) = 1
    rel = ((q - ref).abs() / ref).max()
    assert rel < (1e-5 if dtype == torch.float32 else 1e-13), rel


def test_small_s_series():
    # c = 1 + (s1^2 + s2^2 + s3^2)/6 + s1 s2 s3 / 6 + O(s^4)
    s = torch.tensor([[1e-3, 7e-4, -2e-4], [2e-3, 2e-3, 2e-3], [1e-4, 0.0, 0.0]], dtype=torch.float64)
    series = torch.log1p((s**2).sum(-1) / 6 + s.prod(-1) / 6)
    assert (mf.log_normalizer(s) - series).abs().max() < 1e-11


@pytest.mark.parametrize("dtype", DTYPES)
def test_large_s_asymptotics(dtype):
    s = torch.tensor([[1e3, 1e3, 1e3], [3e3, 2e3, 1e3], [1e4, 1e4, 1e4], [1e4, 8e3, 6e3], [5e3, 4e3, -3e3]], dtype=torch.float64)
    lam = torch.stack([s[:, 1] + s[:, 2], s[:, 0] + s[:, 2], s[:, 0] + s[:, 1]], -1)
    lc_asym = s.sum(-1) - 0.5 * torch.log(8 * math.pi * lam.prod(-1)) + (1 / (8 * lam)).sum(-1)
    h_asym = 1.5 - 0.5 * torch.log(8 * math.pi * lam.prod(-1)) + (1 / (4 * lam)).sum(-1)
    tol_rest = 3.0 / lam.min(-1).values ** 2  # next terms are O(1/Lambda^2)
    x = s.to(dtype)
    lc = mf.log_normalizer(x).double()
    h = mf.entropy_from_singular_values(x).double()
    if dtype == torch.float64:
        assert ((lc - lc_asym).abs() < tol_rest).all()
        assert ((h - h_asym).abs() < tol_rest).all()
    else:  # float32 log c ~ 3e4: relative precision; entropy is O(10) and keeps absolute precision
        assert ((lc - lc_asym).abs() / lc_asym < 1e-6).all()
        assert ((h - h_asym).abs() < 2e-5).all()


def test_float32_no_overflow_up_to_1e4():
    rng = np.random.default_rng(3)
    s = np.concatenate([rng.uniform(0, 1e4, (200, 3)), [[1e4, 1e4, 1e4], [1e4, 1e4, -1e4], [1e4, 0, 0], [1e4, 1e4, 0]]])
    s = np.stack([_proper(v) for v in s])
    x32 = torch.tensor(s, dtype=torch.float32, requires_grad=True)
    lc = mf.log_normalizer(x32)
    lc.sum().backward()
    h = mf.entropy_from_singular_values(x32.detach())
    assert torch.isfinite(lc).all() and torch.isfinite(x32.grad).all() and torch.isfinite(h).all()
    x64 = torch.tensor(s, dtype=torch.float64)
    ref = mf._evaluate(x64)
    assert ((lc.double() - ref["log_c"]).abs() / ref["log_c"].clamp(min=1)).max() < 1e-6
    assert (x32.grad.double() - ref["grad"]).abs().max() < 1e-5
    assert (h.double() - ref["entropy"]).abs().max() < 1e-4


def test_float32_matches_float64_where_lambda_vanishes():
    # Lambda = s1 + s3 ~ 0 (s1 = s2 = -s3): no decay in t, the whole of [0, 2] carries mass.
    s = [[3e3, 3e3, -3e3], [800.0, 800.0, -799.0]]
    a = mf._evaluate(torch.tensor(s, dtype=torch.float32))
    b = mf._evaluate(torch.tensor(s, dtype=torch.float64))
    assert ((a["log_c"].double() - b["log_c"]).abs() / b["log_c"]).max() < 1e-6
    assert (a["entropy"].double() - b["entropy"]).abs().max() < 1e-4


# ----------------------------------------------------------------------------- structure


def test_zero_is_uniform():
    s = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    lc = mf.log_normalizer(s)
    lc.sum().backward()
    assert float(lc.detach().abs().max()) < 1e-15
    assert s.grad.abs().max() < 1e-15
    assert mf.entropy_from_singular_values(s.detach()).abs().max() < 1e-15


def test_symmetry_permutations_and_sign_pairs():
    base = np.array([9.0, 4.0, -1.5])
    s0 = torch.tensor(base[None], dtype=torch.float64)
    lc0 = mf.log_normalizer(s0)
    g0 = mf.grad_log_normalizer(s0)[0].numpy()
    for perm in itertools.permutations(range(3)):
        for flip in ([1, 1, 1], [-1, -1, 1], [-1, 1, -1], [1, -1, -1]):
            v = base[list(perm)] * np.array(flip)
            s = torch.tensor(v[None], dtype=torch.float64, requires_grad=True)
            lc = mf.log_normalizer(s)
            lc.sum().backward()
            assert float(lc.detach()) == pytest.approx(float(lc0), abs=1e-12)
            # chain rule: d/dv_p = g0[perm p] * flip_p (the sign pattern maps v back to base)
            np.testing.assert_allclose(s.grad[0].numpy(), g0[list(perm)] * np.array(flip), atol=1e-12)


def test_leading_shapes_empty_and_half():
    s = torch.rand(2, 5, 3, dtype=torch.float64) * 10
    assert mf.log_normalizer(s).shape == (2, 5)
    torch.testing.assert_close(mf.log_normalizer(s).reshape(-1), mf.log_normalizer(s.reshape(-1, 3)))
    assert mf.entropy_from_singular_values(torch.zeros(0, 3)).shape == (0,)
    assert mf.log_normalizer(torch.zeros(0, 3)).shape == (0,)
    h = torch.tensor([[5.0, 5.0, 5.0]], dtype=torch.float16)
    assert mf.log_normalizer(h).dtype == torch.float16
    assert float(mf.log_normalizer(h)) == pytest.approx(9.974858, rel=1e-3)


def test_bad_singular_values_raise():
    with pytest.raises(ValueError, match=r"shape \(B, 3\)"):
        mf.log_normalizer(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="finite"):
        mf.log_normalizer(torch.tensor([[1.0, float("nan"), 0.0]]))
    with pytest.raises(ValueError, match="finite"):
        mf.entropy_from_singular_values(torch.tensor([[float("inf"), 1.0, 0.0]]))


def test_double_backward_is_refused_clearly():
    s = torch.tensor([[3.0, 2.0, 1.0]], dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(mf.log_normalizer(s).sum(), s, create_graph=True)
    with pytest.raises(RuntimeError):
        g.sum().backward()


# ----------------------------------------------------------------------------- gradients


def test_gradcheck_log_normalizer():
    rng = np.random.default_rng(0)
    rows = [_proper(v) for v in rng.uniform(-30, 30, (6, 3))] + [[0.4, 0.3, 0.1], [250.0, 40.0, -20.0]]
    s = torch.tensor(np.array(rows, dtype=np.float64), requires_grad=True)
    assert torch.autograd.gradcheck(mf.log_normalizer, (s,), eps=1e-6, atol=1e-8, rtol=1e-6)
    unsorted = torch.tensor([[-2.0, 5.0, 3.0], [1.0, -4.0, -6.0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(mf.log_normalizer, (unsorted,), eps=1e-6, atol=1e-8, rtol=1e-6)


def test_gradcheck_nll():
    gen = torch.Generator().manual_seed(1)
    A = (torch.randn(4, 3, 3, dtype=torch.float64, generator=gen) * 6).requires_grad_(True)
    R = _rotations(4, seed=2)
    assert torch.autograd.gradcheck(lambda a: mf.nll(a, R), (A,), eps=1e-6, atol=1e-7, rtol=1e-6)
    assert torch.autograd.gradcheck(lambda a: mf.nll(a, R, rho=1.0), (A,), eps=1e-6, atol=1e-7, rtol=1e-6)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(
    "name", ["zero", "20I", "diag30_10_10", "rank1", "rank2", "negdet"],
)
def test_nll_gradient_finite_at_edge_cases(name, dtype):
    u = torch.tensor([0.6, 0.0, 0.8], dtype=torch.float64)
    A = {
        "zero": torch.zeros(3, 3, dtype=torch.float64),
        "20I": 20 * torch.eye(3, dtype=torch.float64),
        "diag30_10_10": torch.diag(torch.tensor([30.0, 10.0, 10.0], dtype=torch.float64)),
        "rank1": 25 * torch.outer(u, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)),
        "rank2": torch.diag(torch.tensor([12.0, 12.0, 0.0], dtype=torch.float64)),
        "negdet": -15 * torch.eye(3, dtype=torch.float64),
    }[name]
    A = A[None].to(dtype).requires_grad_(True)
    R = _rotations(1, seed=5, dtype=dtype)
    loss = mf.nll(A, R)
    loss.sum().backward()
    assert torch.isfinite(loss).all() and torch.isfinite(A.grad).all()
    # d nll / dA = -R + rho U diag(grad log c) V^T: bounded by |R| + rho |diag| <= 2 per entry
    assert A.grad.abs().max() <= 2.1
    U, s, V = mf.proper_svd(A.detach())
    expect = -R + mf.RHO * U @ torch.diag_embed(mf.grad_log_normalizer(s)) @ V.transpose(-1, -2)
    torch.testing.assert_close(A.grad, expect, atol=1e-5 if dtype == torch.float32 else 1e-10, rtol=0)


# ----------------------------------------------------------------------------- entropy and threshold


def test_threshold_entropy():
    s = torch.full((1, 3), 20.559122, dtype=torch.float64)
    assert abs(float(mf.entropy_from_singular_values(s)) - mf.TAU_U) < 1e-5
    assert abs(float(mf.entropy(torch.diag_embed(s))) - mf.TAU_U) < 1e-5
    h32 = mf.entropy_from_singular_values(s.float())
    assert abs(float(h32) - mf.TAU_U) < 1e-5


def test_rho_floor_of_a_perfect_label():
    # nll(s I | R = I) = -3 s + rho log c(s I) is minimised where d log c / d s_k = 1 / rho
    eye = torch.eye(3, dtype=torch.float64)[None]

    def slope(v: float) -> float:
        A = (v * eye).requires_grad_(True)
        (g,) = torch.autograd.grad(mf.nll(A, eye, rho=mf.RHO).sum(), A)
        return float(torch.diagonal(g, dim1=-2, dim2=-1).sum())

    s_star = optimize.brentq(slope, 5.0, 60.0, xtol=1e-10)
    assert abs(s_star - 20.628984) < 1e-3
    assert abs(float(mf.entropy(s_star * eye)) - (-5.673154)) < 1e-5
    assert float(mf.entropy(s_star * eye)) < mf.TAU_U
    values = [float(mf.nll(v * eye, eye)) for v in (s_star - 0.5, s_star, s_star + 0.5)]
    assert values[1] < values[0] and values[1] < values[2]


@pytest.mark.parametrize("dtype", DTYPES)
def test_entropy_invariant_to_rotations(dtype):
    gen = torch.Generator().manual_seed(7)
    A = torch.randn(5, 3, 3, dtype=torch.float64, generator=gen) * torch.tensor([1.0, 5.0, 20.0, 80.0, 300.0],
                                                                                   dtype=torch.float64)[:, None, None]
    Q1, Q2 = _rotations(5, seed=8), _rotations(5, seed=9)
    h = mf.entropy(A.to(dtype))
    h_rot = mf.entropy((Q1 @ A @ Q2).to(dtype))
    torch.testing.assert_close(h, h_rot, atol=2e-5 if dtype == torch.float32 else 1e-10, rtol=0)
    assert (h <= 0).all()


def test_entropy_monotone_in_concentration():
    v = torch.tensor([0.0, 0.5, 2.0, 8.0, 20.0, 80.0, 400.0, 3000.0], dtype=torch.float64)
    h = mf.entropy_from_singular_values(v[:, None].expand(-1, 3))
    assert (h.diff() < 0).all()


# ----------------------------------------------------------------------------- matrices


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", [1, 7])
def test_proper_svd(dtype, batch):
    gen = torch.Generator().manual_seed(batch)
    A = torch.randn(batch, 3, 3, dtype=torch.float64, generator=gen).to(dtype)
    A[0] = -A[0].abs() if batch > 1 else A[0]
    U, s, V = mf.proper_svd(A)
    eye = torch.eye(3, dtype=dtype)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(U @ torch.diag_embed(s) @ V.transpose(-1, -2), A, atol=tol * 10, rtol=0)
    for M in (U, V):
        torch.testing.assert_close(M.transpose(-1, -2) @ M, eye.expand_as(M), atol=tol, rtol=0)
        torch.testing.assert_close(torch.linalg.det(M), torch.ones(batch, dtype=dtype), atol=tol, rtol=0)
    assert (s[:, 0] >= s[:, 1] - tol).all() and (s[:, 1] >= s[:, 2].abs() - tol).all()
    torch.testing.assert_close(torch.sign(s[:, 2]), torch.sign(torch.linalg.det(A)))


def test_proper_svd_only_s_in_graph():
    A = torch.randn(3, 3, 3, dtype=torch.float64, requires_grad=True)
    U, s, V = mf.proper_svd(A)
    assert not U.requires_grad and not V.requires_grad and s.requires_grad
    s.sum().backward()  # d sum(s) / dA = U V^T
    torch.testing.assert_close(A.grad, U @ V.transpose(-1, -2))


def test_mode_is_nearest_rotation():
    A = torch.randn(6, 3, 3, dtype=torch.float64)
    torch.testing.assert_close(mf.mode(A), project_to_so3(A))
    R = _rotations(2, seed=3)
    torch.testing.assert_close(mf.mode(17.0 * R), R)


def test_matrix_from_vector_row_major():
    x = torch.arange(18, dtype=torch.float32).reshape(2, 9)
    A = mf.matrix_from_vector(x)
    assert A.shape == (2, 3, 3) and float(A[1, 0, 2]) == 11.0 and float(A[0, 2, 1]) == 7.0
    with pytest.raises(ValueError, match="9"):
        mf.matrix_from_vector(torch.zeros(2, 6))


def test_matrix_input_validation():
    with pytest.raises(ValueError, match=r"\(B, 3, 3\)"):
        mf.entropy(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="same shape"):
        mf.nll(torch.zeros(2, 3, 3), torch.zeros(3, 3, 3))
    with pytest.raises(ValueError, match="floating"):
        mf.proper_svd(torch.zeros(1, 3, 3, dtype=torch.long))


def test_constants():
    assert mf.TAU_U == -5.668 and mf.RHO == 1.025


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", DTYPES)
def test_cuda_matches_cpu(dtype):
    s = torch.tensor([[0.0, 0.0, 0.0], [3.0, 2.0, -1.0], [50.0, 40.0, 30.0], [1e4, 1e4, 1e4]], dtype=dtype)
    x = s.cuda().requires_grad_(True)
    lc = mf.log_normalizer(x)
    lc.sum().backward()
    ref = mf._evaluate(s)
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    assert ((lc.cpu() - ref["log_c"]).abs() / ref["log_c"].abs().clamp(min=1)).max() < tol
    assert (x.grad.cpu() - ref["grad"]).abs().max() < 10 * tol
