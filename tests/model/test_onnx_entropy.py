"""The ONNX graph's entropy (plain ops: Jacobi singular values, Chebyshev Bessel fits) equals xvo.fisher.entropy."""

from __future__ import annotations

import torch

from xvo import fisher as mf
from xvo.model.export import GraphEntropy


def test_graph_entropy_equals_the_reference():
    g = torch.Generator().manual_seed(0)
    scales = (0.01, 0.3, 1.0, 3.0, 10.0, 100.0, 1000.0, 1e4)
    A = torch.cat([torch.randn(100, 3, 3, generator=g, dtype=torch.float64) * s for s in scales])
    special = torch.stack([torch.zeros(3, 3), 20 * torch.eye(3), torch.diag(torch.tensor([50.0, 50.0, -50.0])),
                           torch.diag(torch.tensor([5.0, 1.0, 0.0]))]).double()  # A = 0, repeated, det < 0, rank 2
    A = torch.cat([A, special])
    ref, got = mf.entropy(A), GraphEntropy()(A)
    assert ref.min() < -10 and ref.max() > -1e-3  # from confident to near-uniform
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-9)
    _, s, _ = mf.proper_svd(A)
    torch.testing.assert_close(torch.stack(GraphEntropy.singular_values(A), 1), s, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(GraphEntropy()(A.float()), ref, rtol=0, atol=1e-5)  # float32 A: computed in float64
