"""Matrix-Fisher distribution on SO(3): exact normaliser, entropy, loss, sampler.

p(R | A) = exp(tr(A^T R)) / c(A), a density with respect to the NORMALISED Haar measure
on SO(3) (total mass 1), so c(0) = 1 and the uniform distribution has entropy 0
(docs/fisher.md). With the proper SVD A = U diag(s) V^T (U, V in SO(3),
s1 >= s2 >= |s3|) the mode is U V^T and c depends on s only.

How log c is computed
---------------------
With Lambda = s1 + s3, a = s2 - s3, b = s2 + s3 (all >= 0 for proper s) the exact
one-dimensional integral of c (docs/fisher.md) reads

    log c = s1 + s2 + s3 + log Z,    Z = 1/2 int_0^2 g(t) dt,
    g(t)  = i0e(a t / 2) * i0e(b (2 - t) / 2) * exp(-Lambda t),      0 < g <= 1,

so nothing overflows in float32 or float64 (the exp(sum s) factor is analytic). Since
b <= Lambda, the Bessel factor's feature at t -> 2 (width 1/b) always carries a weight
<= exp(-2 Lambda): only the end t = 0 needs refinement. The integral uses a fixed
Gauss-Legendre node set on the panels 0, 4^-m, ..., 1/4, 1, 2 with 4^m >= 8 (s1 + s2)
(m from the batch maximum; node sets cached per (m, dtype, device)), 8 points per panel in
float32 and 16 in float64: about 56 nodes for s <= 50, 88 for s <= 1e4 in float32. Measured
error (against 30-digit references, 0 <= s <= 1e4): ~1e-16 relative in log c and ~1e-14
absolute in entropy and gradient in float64; float32 is limited by its own rounding.

All three derivatives come from the same integrand (differentiating under the integral,
with d/dx log i0e(x) = I1(x)/I0(x) - 1 =: -q(x)):

    1 - d log c/d s1 = E[t],
    1 - d log c/d s2 = E[t/2 q(alpha)] + E[(2-t)/2 q(beta)],
    1 - d log c/d s3 = E[t] - E[t/2 q(alpha)] + E[(2-t)/2 q(beta)],

with alpha = a t/2, beta = b (2-t)/2 and E the average under g. The entropy follows
without the cancellation of log c - s . grad log c (two numbers of size sum s):

    H = log Z + Lambda E[t] + a E[t/2 q(alpha)] + b E[(2-t)/2 q(beta)]   (every term >= 0
    except log Z),

and q(x) = 1 - I1/I0 is evaluated from its asymptotic series for large x, where the
difference i0e - i1e would cancel. One evaluation of two i0e per node serves log c, the
gradient, the entropy and the rotation covariance (torch's i0e is the costly part).

>>> import torch
>>> s = torch.tensor([[20.559122, 20.559122, 20.559122]], dtype=torch.float64)
>>> round(float(entropy_from_singular_values(s)), 4)
-5.668
>>> A = 10.0 * torch.eye(3).expand(2, 3, 3)
>>> R = sample(A, 5, generator=torch.Generator().manual_seed(0))
>>> tuple(R.shape)
(2, 5, 3, 3)
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.autograd.function import once_differentiable

from .constants import RHO, TAU_U  # the paper's values, defined torch-free for the CLI's help

__all__ = [
    "RHO",
    "TAU_U",
    "axis_spread",
    "entropy",
    "entropy_from_singular_values",
    "grad_log_normalizer",
    "log_normalizer",
    "matrix_from_vector",
    "mean_rotation",
    "mode",
    "nll",
    "proper_svd",
    "rotation_covariance",
    "sample",
]


# (geometric panel ratio, Gauss-Legendre points per panel): quadrature error in log c below
# 1e-7 (float32) and 1e-15 relative (float64) over 0 <= s <= 1e4.
_SCHEME = {torch.float32: (4.0, 8), torch.float64: (4.0, 16)}
_MAX_LEVELS = 60
_EXP_CAP = {torch.float32: 60.0, torch.float64: 600.0}
_MAX_CANDIDATES = 1 << 21  # sampler memory bound per rejection round

# q(x) = 1 - I1(x)/I0(x) ~ sum_k c_k x^-k (exact rationals from the Hankel expansions);
# used for x >= x0, where it is accurate to ~5e-9 (float32, 8 terms) / ~3e-16 (float64, 12 terms)
# relative, and where 1 - i1e/i0e would lose up to log10(2x) digits.
_Q_SERIES = [1 / 2, 1 / 8, 1 / 8, 25 / 128, 13 / 32, 1073 / 1024, 103 / 32, 375733 / 32768, 23797 / 512,
             55384775 / 262144, 2180461 / 2048, 24713030909 / 4194304]
_Q_SWITCH = {torch.float32: (20.0, 8), torch.float64: (50.0, 12)}

_NODE_CACHE: dict[tuple, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}


# ----------------------------------------------------------------------------- quadrature


def _levels(smax: float, ratio: float) -> int:
    """Number m of geometric levels: ratio^m >= 8 (s1 + s2), at least 1."""
    if not math.isfinite(smax):
        raise ValueError(f"matrix-Fisher: singular values must be finite, got max(s1 + s2) = {smax}")
    if smax <= 1 / 32:
        return 1
    return min(_MAX_LEVELS, max(1, math.ceil(math.log(8.0 * smax) / math.log(ratio) - 1e-12)))


def _nodes(m: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fixed node set on [0, 2]: t (T,), 2 - t (T,) (exact, not rounded from t), weights (T,).

    Panels 0, r^-m, ..., 1/r, 1, 2, each with the Gauss-Legendre rule (r, points from _SCHEME).
    Built in float64 and cached per (m, dtype, device)."""
    key = (m, dtype, device)
    hit = _NODE_CACHE.get(key)
    if hit is not None:
        return hit
    ratio, points = _SCHEME[dtype]
    x, w = np.polynomial.legendre.leggauss(points)
    edges = np.array([0.0] + [ratio**-p for p in range(m, 0, -1)] + [1.0, 2.0])
    lo, hi = edges[:-1, None], edges[1:, None]
    t = ((hi - lo) / 2 * x + (hi + lo) / 2).ravel()
    tc = ((hi - lo) / 2 * -x + (2.0 - (hi + lo) / 2)).ravel()  # 2 - t without rounding t first
    wt = ((hi - lo) / 2 * w).ravel()
    out = tuple(torch.as_tensor(v, dtype=dtype, device=device) for v in (t, tc, wt))
    _NODE_CACHE[key] = out
    return out


def _one_minus_bessel_ratio(x: torch.Tensor, i0e_x: torch.Tensor) -> torch.Tensor:
    """q(x) = 1 - I1(x)/I0(x) for x >= 0, same shape, accurate to a few ulp relative."""
    x0, terms = _Q_SWITCH[x.dtype]
    small = x < x0
    any_small, all_small = bool(small.any()), bool(small.all())  # skip a branch nobody needs
    direct = 1.0 - torch.special.i1e(x) / i0e_x if any_small else None
    if all_small:
        return direct
    y = torch.clamp(x, min=x0).reciprocal_()
    series = torch.full_like(y, _Q_SERIES[terms - 1])
    for c in reversed(_Q_SERIES[: terms - 1]):
        series.mul_(y).add_(c)
    series.mul_(y)
    return series if direct is None else torch.where(small, direct, series)


def _canonical(s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Any (N, 3) s -> proper (s1 >= s2 >= |s3|), the index of each sorted entry, d canon / d s.

    c is invariant under permutations of s and under flipping the sign of two entries
    (conjugation by diag(+-1) in SO(3)), so sorting |s| and giving the last the sign of
    prod(s) loses nothing."""
    sign = torch.where(s < 0, -1.0, 1.0).to(s.dtype)
    total = sign.prod(-1, keepdim=True)
    mag, order = s.abs().sort(-1, descending=True)
    chain = torch.gather(sign, -1, order)  # d |s_p| / d s_p
    chain = torch.cat([chain[:, :2], chain[:, 2:] * total], -1)
    canon = torch.cat([mag[:, :2], mag[:, 2:] * total], -1)
    return canon, order, chain


def _evaluate(s: torch.Tensor, need_moments: bool = True) -> dict[str, torch.Tensor]:
    """The integrals for (N, 3) floating s: log c (N,) and, if need_moments, grad (N, 3),
    entropy (N,) and var (N, 3) (see rotation_covariance), all in the input's order."""
    canon, order, chain = _canonical(s)
    n = s.shape[0]
    out: dict[str, torch.Tensor] = {}
    if n == 0:
        out["log_c"] = s.new_zeros(0)
        if need_moments:
            out.update(grad=s.new_zeros(0, 3), entropy=s.new_zeros(0), var=s.new_zeros(0, 3))
        return out
    s1, s2, s3 = canon.unbind(-1)
    lam = torch.clamp(s1 + s3, min=0.0)  # >= 0 exactly for proper s; clamp rounding
    a = torch.clamp(s2 - s3, min=0.0)
    b = torch.clamp(s2 + s3, min=0.0)
    m = _levels(float((s1 + s2).max()), _SCHEME[s.dtype][0])
    t, tc, w = _nodes(m, s.dtype, s.device)
    alpha = (0.5 * a)[:, None] * t  # (N, T)
    beta = (0.5 * b)[:, None] * tc
    i0a = torch.special.i0e(alpha)
    i0b = torch.special.i0e(beta)
    # the clamp keeps g and its products normal numbers (denormals slow every op tenfold);
    # it changes Z by < exp(-cap) relative to its tail, far below the rounding of Z
    cap = _EXP_CAP[s.dtype]
    g = i0a * i0b * torch.exp(torch.clamp(lam[:, None] * t, max=cap).neg_())
    m0 = g @ w
    log_z = torch.log(0.5 * m0)
    out["log_c"] = s1 + s2 + s3 + log_z
    if not need_moments:
        return out
    e_t = (g @ (w * t)) / m0
    e_a = ((g * _one_minus_bessel_ratio(alpha, i0a)) @ (0.5 * w * t)) / m0
    e_b = ((g * _one_minus_bessel_ratio(beta, i0b)) @ (0.5 * w * tc)) / m0
    # 1 - grad, per canonical index; entropy and variances as sums of non-negative terms
    one_minus = torch.stack([e_t, e_a + e_b, e_t - e_a + e_b], -1)
    var = torch.stack([2.0 * e_b, 2.0 * (e_t - e_a), 2.0 * e_a], -1)
    inverse = torch.argsort(order, -1)
    out["grad"] = torch.gather((1.0 - one_minus) * chain, -1, inverse)
    out["entropy"] = log_z + lam * e_t + a * e_a + b * e_b
    out["var"] = torch.gather(var, -1, inverse)
    return out


def _prepare_s(s: torch.Tensor, name: str) -> tuple[torch.Tensor, torch.Size, torch.dtype]:
    if not isinstance(s, torch.Tensor):
        s = torch.as_tensor(s)
    if s.ndim < 1 or s.shape[-1] != 3:
        raise ValueError(f"{name}: expected singular values of shape (B, 3), got {tuple(s.shape)}")
    dtype = s.dtype if s.is_floating_point() else torch.get_default_dtype()
    work = torch.float64 if dtype == torch.float64 else torch.float32  # half precision: compute in float32
    return s.to(work).reshape(-1, 3), s.shape[:-1], dtype


class _LogNormalizer(torch.autograd.Function):
    """log c(s) for (N, 3) s; backward uses the analytic gradient computed in forward."""

    @staticmethod
    def forward(ctx, s: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        res = _evaluate(s, need_moments=ctx.needs_input_grad[0])
        if ctx.needs_input_grad[0]:
            ctx.save_for_backward(res["grad"])
        return res["log_c"]

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        (grad,) = ctx.saved_tensors
        return grad_out[:, None] * grad


def log_normalizer(s: torch.Tensor) -> torch.Tensor:
    """log c(s): (B, 3) proper singular values -> (B,) (normalised Haar measure, log c(0) = 0).

    Differentiable (analytic gradient, first order only); float32 or float64, CPU or CUDA;
    any leading shape (..., 3) -> (...). s need not be sorted: c is symmetric under
    permutations and pairwise sign flips, and the input is brought into proper form.

    >>> s = torch.tensor([[20.0, 20.0, 20.0]], dtype=torch.float64, requires_grad=True)
    >>> lc = log_normalizer(s); lc.sum().backward()
    >>> round(float(lc.detach()), 6), round(float(s.grad[0, 0]), 6)
    (52.864152, 0.974838)
    """
    flat, lead, dtype = _prepare_s(s, "log_normalizer")
    return _LogNormalizer.apply(flat).reshape(lead).to(dtype)


def grad_log_normalizer(s: torch.Tensor) -> torch.Tensor:
    """d log c / d s: (B, 3) -> (B, 3), not differentiable. E[R] = U diag(grad) V^T."""
    flat, lead, dtype = _prepare_s(s, "grad_log_normalizer")
    with torch.no_grad():
        return _evaluate(flat)["grad"].reshape(*lead, 3).to(dtype)


def entropy_from_singular_values(s: torch.Tensor) -> torch.Tensor:
    """Differential entropy (nats, uniform = 0, always <= 0): (B, 3) -> (B,).

    H = log c - sum_k s_k d log c/d s_k, formed as a sum of non-negative integrals plus
    log Z (no cancellation). Not differentiable (returned without a graph): it ranks and
    filters predictions."""
    flat, lead, dtype = _prepare_s(s, "entropy_from_singular_values")
    with torch.no_grad():
        return _evaluate(flat)["entropy"].reshape(lead).to(dtype)


# ----------------------------------------------------------------------------- matrices


def _check_matrix(A: torch.Tensor, name: str) -> None:
    if not isinstance(A, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(A).__name__}")
    if A.ndim < 2 or A.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected matrices of shape (B, 3, 3), got {tuple(A.shape)}")
    if not A.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got {A.dtype}")


def proper_svd(A: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Proper SVD A = U diag(s) V^T: (B, 3, 3) -> U (B, 3, 3), s (B, 3), V (B, 3, 3).

    U, V in SO(3) and s1 >= s2 >= |s3| (s3 < 0 where det A < 0). U and V are computed
    without a graph; s = diag(U^T A V) is differentiable in A with d s_k / d A = u_k v_k^T,
    which stays finite where singular values coincide (A = 0, A = 20 I): only s enters
    the graph, as the loss needs."""
    _check_matrix(A, "proper_svd")
    if A.dtype in (torch.float16, torch.bfloat16):  # no half-precision SVD kernels
        U, s, V = proper_svd(A.float())
        return U.to(A.dtype), s.to(A.dtype), V.to(A.dtype)
    with torch.no_grad():
        U, _, Vh = torch.linalg.svd(A)
        V = Vh.transpose(-1, -2)
        fix = torch.ones(A.shape[:-2] + (3,), dtype=A.dtype, device=A.device)
        U = U * torch.cat([fix[..., :2], torch.sign(torch.linalg.det(U))[..., None]], -1)[..., None, :]
        V = V * torch.cat([fix[..., :2], torch.sign(torch.linalg.det(V))[..., None]], -1)[..., None, :]
    s = torch.einsum("...ji,...jk,...ki->...i", U, A, V)
    return U, s, V


def mode(A: torch.Tensor) -> torch.Tensor:
    """The most likely rotation U V^T: (B, 3, 3) -> (B, 3, 3), without a graph (its derivative
    is unbounded where singular values coincide)."""
    U, _, V = proper_svd(A)
    return U @ V.transpose(-1, -2)


def matrix_from_vector(x: torch.Tensor) -> torch.Tensor:
    """The network's 9 Fisher outputs (B, 9) -> A (B, 3, 3), row-major (A[i, j] = x[3 i + j])."""
    if x.shape[-1] != 9:
        raise ValueError(f"matrix_from_vector: expected (B, 9) Fisher parameters, got {tuple(x.shape)}")
    return x.reshape(*x.shape[:-1], 3, 3)


def entropy(A: torch.Tensor) -> torch.Tensor:
    """Entropy of MF(A) in nats relative to the uniform distribution: (B, 3, 3) -> (B,).

    Depends only on the singular values, so it is invariant to A -> Q1 A Q2 (Q1, Q2 in SO(3)).
    Pseudo-labels are kept where entropy(A) < TAU_U. Not differentiable."""
    _, s, _ = proper_svd(A)
    return entropy_from_singular_values(s.detach())


def nll(A: torch.Tensor, R: torch.Tensor, rho: float = RHO) -> torch.Tensor:
    """Negative log likelihood -tr(A^T R) + rho log c(s): A, R (B, 3, 3) -> (B,).

    rho = 1 is the exact NLL; the default 1.025 over-regularises (caps the concentration).
    Only s enters the graph (U, V detached), so d nll / d A = -R + rho U diag(grad log c) V^T
    is bounded and finite at repeated singular values."""
    _check_matrix(A, "nll")
    if R.shape != A.shape:
        raise ValueError(f"nll: A and R must have the same shape, got {tuple(A.shape)} and {tuple(R.shape)}")
    _, s, _ = proper_svd(A)
    return -(A * R).sum((-2, -1)) + rho * log_normalizer(s)


def mean_rotation(A: torch.Tensor) -> torch.Tensor:
    """E[R] = U diag(d log c / d s) V^T: (B, 3, 3) -> (B, 3, 3) (not a rotation), no graph."""
    U, s, V = proper_svd(A)
    with torch.no_grad():
        return U @ torch.diag_embed(grad_log_normalizer(s)) @ V.transpose(-1, -2)


def rotation_covariance(A: torch.Tensor) -> torch.Tensor:
    """Covariance (rad^2) of the rotation error in the frame of the mode: (B, 3, 3) -> (B, 3, 3).

    The error is E = M^T R with M = mode(A) (so R = M E), written as the vector
    w = 2 sin(theta/2) n = 2 q_xyz (axis n, angle theta, unit quaternion of E with
    q_w >= 0), which equals the rotation vector so3_log(E) up to O(theta^3). For this
    coordinate the covariance is EXACT, from first moments: with R' = U^T R V ~ MF(diag s),
    E[R'_kk] = 1 - 2 (E[q_i^2] + E[q_j^2]), hence Cov(w) = V diag(v) V^T with
    v_k = sum_l (1 - g_l) - 2 (1 - g_k), g = d log c / d s (evaluated without cancellation);
    cross terms in the principal frame vanish by symmetry. For a concentrated distribution
    v_k ~ 1 / (s_i + s_j); for the uniform one Cov = I. No graph."""
    U, s, V = proper_svd(A)
    flat, lead, dtype = _prepare_s(s.detach(), "rotation_covariance")
    with torch.no_grad():
        var = torch.clamp(_evaluate(flat)["var"], min=0.0).reshape(*lead, 3).to(dtype)
        return V @ torch.diag_embed(var) @ V.transpose(-1, -2)


def axis_spread(A: torch.Tensor, degrees: bool = True) -> torch.Tensor:
    """Per-axis standard deviation of the rotation error about the mode's x, y, z axes
    (square root of the diagonal of rotation_covariance): (B, 3, 3) -> (B, 3), degrees or rad.
    About 9 degrees per axis at the threshold TAU_U (isotropic s = 20.56)."""
    sd = torch.sqrt(torch.diagonal(rotation_covariance(A), dim1=-2, dim2=-1))
    return torch.rad2deg(sd) if degrees else sd


# ----------------------------------------------------------------------------- sampling


def _bingham_b(lam: torch.Tensor, iters: int = 80) -> torch.Tensor:
    """Root b in [1, 4] of sum_i 1 / (b + 2 lam_i) = 1 for (N, 4) lam >= 0 (bisection, vectorised)."""
    lo = torch.ones(lam.shape[0], dtype=lam.dtype, device=lam.device)
    hi = torch.full_like(lo, 4.0)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        above = (1.0 / (mid[:, None] + 2.0 * lam)).sum(-1) > 1.0  # f decreasing: root is right of mid
        lo = torch.where(above, mid, lo)
        hi = torch.where(above, hi, mid)
    return 0.5 * (lo + hi)


def _sample_bingham(lam: torch.Tensor, n: int, generator: torch.Generator | None) -> torch.Tensor:
    """n unit 4-vectors per row with density prop. to exp(-sum_i lam_i x_i^2), (N, 4) lam >= 0
    -> (N, n, 4). Rejection from the angular central Gaussian envelope of Kent, Ganeiber and
    Mardia (2013), acceptance >= 44 % at any concentration; rows are drawn together."""
    q = 4.0
    rows = lam.shape[0]
    b = _bingham_b(lam)
    omega = 1.0 + 2.0 * lam / b[:, None]  # (N, 4) diagonal of the envelope's precision
    log_m = -(q - b) / 2 + (q / 2) * torch.log(q / b)
    out = lam.new_zeros(rows, n, 4)
    filled = torch.zeros(rows, dtype=torch.long, device=lam.device)
    row_idx = torch.arange(rows, device=lam.device)[:, None]
    while bool((filled < n).any()):
        # acceptance is >= 44 % (measured over 0 <= s <= 1e4): ask for 2.3x what is missing,
        # capped so that one round holds at most ~2M candidates whatever B and n are
        k = min(math.ceil(2.3 * int((n - filled).max())) + 16, max(64, _MAX_CANDIDATES // rows))
        z = torch.randn(rows, k, 4, dtype=lam.dtype, device=lam.device, generator=generator)
        y = z / torch.sqrt(omega)[:, None, :]
        x = y / torch.linalg.vector_norm(y, dim=-1, keepdim=True)
        x2 = x * x
        log_ratio = -(x2 * lam[:, None]).sum(-1) + (q / 2) * torch.log((x2 * omega[:, None]).sum(-1)) - log_m[:, None]
        u = torch.rand(rows, k, dtype=lam.dtype, device=lam.device, generator=generator)
        accept = torch.log(u) < log_ratio
        pos = filled[:, None] + torch.cumsum(accept.long(), -1) - 1
        keep = accept & (pos < n)
        out[row_idx.expand(-1, k)[keep], pos[keep]] = x[keep]
        filled = torch.clamp(filled + accept.long().sum(-1), max=n)
    return out


def sample(A: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """n independent draws from MF(A) for each A: (B, 3, 3) -> (B, n, 3, 3), no graph.

    R = U R' V^T with R' ~ MF(diag s); R' is drawn as a unit quaternion q = (x, y, z, w)
    from the Bingham density exp(sum_k lam_k q_k^2), since tr(diag(s) R(q)) = q^T diag(lam) q
    with lam = (s1 - s2 - s3, s2 - s1 - s3, s3 - s1 - s2, s1 + s2 + s3)."""
    from .geometry import quaternion_to_rotation

    _check_matrix(A, "sample")
    if int(n) < 0:
        raise ValueError(f"sample: n must be >= 0, got {n}")
    n = int(n)
    lead = A.shape[:-2]
    with torch.no_grad():
        U, s, V = proper_svd(A.reshape(-1, 3, 3))
        s64 = s.to(torch.float64)
        s1, s2, s3 = s64.unbind(-1)
        # Kent's form exp(-x^T L x) with L >= 0: lam_w - lam_k = 2 (s_i + s_j) for k = x, y, z
        lam = torch.clamp(torch.stack([2 * (s2 + s3), 2 * (s1 + s3), 2 * (s1 + s2), torch.zeros_like(s1)], -1), min=0.0)
        if generator is not None and generator.device.type != lam.device.type:
            raise ValueError(f"sample: generator is on {generator.device}, A on {lam.device}")
        quat = _sample_bingham(lam, n, generator)
        Rp = quaternion_to_rotation(quat).to(A.dtype)  # (N, n, 3, 3)
        R = U[:, None] @ Rp @ V.transpose(-1, -2)[:, None]
    return R.reshape(*lead, n, 3, 3)
