import pytest
import torch
import torch.nn.functional as F

from xvo.model.correlation import correlation, resize_flow, warp


def naive_correlation(f1, f2, md):
    """Reference: explicit per-shift, per-position definition with zeros outside f2."""
    b, c, h, w = f1.shape
    d = 2 * md + 1
    out = torch.zeros(b, d * d, h, w, dtype=f1.dtype)
    for dy in range(-md, md + 1):
        for dx in range(-md, md + 1):
            k = (dy + md) * d + (dx + md)
            for y in range(h):
                for x in range(w):
                    yy, xx = y + dy, x + dx
                    if 0 <= yy < h and 0 <= xx < w:
                        out[:, k, y, x] = (f1[:, :, y, x] * f2[:, :, yy, xx]).sum(1) / c
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("md", [0, 1, 2, 4])
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("width", [7, 16, 19])  # narrower than a tile, one tile, a tile and a part
def test_matches_definition(dtype, md, batch, width):
    g = torch.Generator().manual_seed(md + batch)
    f1 = torch.randn(batch, 5, 6, width, generator=g, dtype=dtype)
    f2 = torch.randn(batch, 5, 6, width, generator=g, dtype=dtype)
    got = correlation(f1, f2, md)
    assert got.shape == (batch, (2 * md + 1) ** 2, 6, width) and got.dtype == dtype
    assert got.is_contiguous()
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(got, naive_correlation(f1, f2, md), atol=tol, rtol=tol)


@pytest.mark.parametrize("shape", [(1, 32, 24, 40), (2, 64, 12, 20), (1, 8, 3, 5)])
def test_tiled_products_equal_the_shift_loop_and_keep_channels_last(shape):
    from xvo.model.correlation import _correlation_loop

    g = torch.Generator().manual_seed(3)
    f1, f2 = (torch.randn(shape, generator=g).contiguous(memory_format=torch.channels_last) for _ in range(2))
    got = correlation(f1, f2, 4)
    torch.testing.assert_close(got, _correlation_loop(f1, f2, 4), atol=1e-6, rtol=1e-5)
    assert got.is_contiguous(memory_format=torch.channels_last)  # the next concat and conv need no conversion


def test_bf16_correlation_stays_within_bf16_rounding_of_float32():
    g = torch.Generator().manual_seed(4)
    f1, f2 = (torch.randn(1, 32, 24, 40, generator=g) for _ in range(2))
    ref = correlation(f1, f2, 4)
    got = correlation(f1.bfloat16(), f2.bfloat16(), 4)
    assert got.dtype == torch.bfloat16
    # inputs rounded to bf16 (8 bits of mantissa), products accumulated in float32
    assert float((got.float() - ref).abs().max()) < 0.02 * float(ref.abs().max())


def test_onnx_tracing_takes_the_shift_loop():
    f1, f2 = torch.randn(1, 4, 5, 6), torch.randn(1, 4, 5, 6)
    traced = torch.jit.trace(lambda a, b: correlation(a, b, 1), (f1, f2))
    graph = str(traced.graph)
    assert "as_strided" not in graph and "matmul" not in graph
    torch.testing.assert_close(traced(f1, f2), correlation(f1, f2, 1), atol=1e-6, rtol=1e-5)


def test_custom_backward_gradcheck():
    g = torch.Generator().manual_seed(0)
    f1 = torch.randn(2, 3, 5, 6, generator=g, dtype=torch.float64, requires_grad=True)
    f2 = torch.randn(2, 3, 5, 6, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: correlation(a, b, 2), (f1, f2))


@pytest.mark.parametrize("which", [0, 1])
def test_backward_single_input_needing_grad(which):
    f = [torch.randn(1, 4, 5, 5, dtype=torch.float64) for _ in range(2)]
    f[which].requires_grad_(True)
    correlation(f[0], f[1], 1).square().sum().backward()
    assert f[which].grad is not None and f[1 - which].grad is None


def test_custom_backward_equals_autograd_of_plain_loop():
    from xvo.model.correlation import _correlation_loop

    g = torch.Generator().manual_seed(1)
    a = torch.randn(2, 8, 9, 11, generator=g, requires_grad=True)
    b = torch.randn(2, 8, 9, 11, generator=g, requires_grad=True)
    w = torch.randn(2, 81, 9, 11, generator=g)
    ga = torch.autograd.grad((correlation(a, b, 4) * w).sum(), (a, b))
    gb = torch.autograd.grad((_correlation_loop(a, b, 4) * w).sum(), (a, b))
    for x, y in zip(ga, gb, strict=True):
        torch.testing.assert_close(x, y, atol=1e-6, rtol=1e-5)


def test_peak_at_true_shift():
    f2 = torch.randn(1, 16, 12, 12)
    f1 = torch.roll(f2, shifts=(-1, 2), dims=(2, 3))  # f1(y, x) = f2(y + 1, x - 2)
    c = correlation(f1, f2, 3)[0, :, 4:8, 4:8].mean((1, 2))
    assert int(c.argmax()) == (1 + 3) * 7 + (-2 + 3)


def test_shape_errors():
    with pytest.raises(ValueError, match="equal"):
        correlation(torch.zeros(1, 2, 3, 3), torch.zeros(1, 2, 3, 4), 1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_warp_zero_flow_is_identity_and_integer_flow_shifts(dtype):
    x = torch.randn(2, 3, 6, 8, dtype=dtype)
    torch.testing.assert_close(warp(x, torch.zeros(2, 2, 6, 8, dtype=dtype)), x)
    flow = torch.zeros(2, 2, 6, 8, dtype=dtype)
    flow[:, 0] = 1.0  # out(y, x) = x(y, x + 1)
    out = warp(x, flow)
    torch.testing.assert_close(out[..., :-1], x[..., 1:])
    assert torch.all(out[..., -1] == 0)  # sampled one pixel past the border: zeros


def test_warp_under_autocast_keeps_the_features_precision():
    x = torch.randn(1, 3, 6, 8).bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = warp(x, torch.zeros(1, 2, 6, 8))  # autocast samples in float32
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out, x)


def test_resize_flow_scales_values():
    flow = torch.ones(1, 2, 4, 5)
    out = resize_flow(flow, (8, 15))
    assert out.shape == (1, 2, 8, 15)
    torch.testing.assert_close(out[0, 0], torch.full((8, 15), 3.0))
    torch.testing.assert_close(out[0, 1], torch.full((8, 15), 2.0))
    assert resize_flow(flow, (4, 5)) is flow
    # consistent with interpolation of the field itself
    torch.testing.assert_close(F.interpolate(flow, size=(8, 15)), torch.ones(1, 2, 8, 15))
