"""The released encoder's building blocks (encoder.variant: maskflownet), each against its
definition written out independently: MaskFlownet's triangle-kernel up-sampling, torchvision's
deformable convolution (a per-pixel loop here, torchvision itself where installed), the
validity-masked warp."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from xvo.model import build_model, model_config
from xvo.model.maskflownet import deform_conv_shared_offset, upsample_linear, warp_valid

DTYPES = [torch.float32, torch.float64]


def _triangle_upsample(x: torch.Tensor, f: int) -> torch.Tensor:
    """MaskFlownet's definition: a (2f-1)-tap triangle kernel transposed conv with stride f on the
    input padded by one replicated sample at the end, the last output row and column dropped."""
    b, c, h, w = x.shape
    k = 2 * f - 1
    tri = 1 - (torch.arange(k, dtype=x.dtype) - (f - 1)).abs() / f
    kernel = (tri[:, None] * tri[None, :]).view(1, 1, k, k)
    y = F.pad(x.reshape(b * c, 1, h, w), [0, 1, 0, 1], mode="replicate")
    y = F.conv_transpose2d(y, kernel, stride=f, padding=f - 1)[:, :, :-1, :-1]
    return y.reshape(b, c, h * f, w * f)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("factor", [1, 2, 4])
@pytest.mark.parametrize("shape", [(1, 1, 3, 5), (2, 3, 6, 10)])
def test_upsample_linear_is_maskflownets_triangle_kernel(dtype, factor, shape):
    x = torch.randn(shape, dtype=dtype, generator=torch.Generator().manual_seed(1))
    want = x if factor == 1 else _triangle_upsample(x, factor)
    torch.testing.assert_close(upsample_linear(x, factor), want)


def test_upsample_linear_is_not_f_interpolate():
    # the reason it exists: bilinear with align_corners=False puts the samples elsewhere
    x = torch.arange(4.0).view(1, 1, 1, 4).expand(1, 1, 2, 4).contiguous()
    assert not torch.allclose(upsample_linear(x, 2), F.interpolate(x, scale_factor=2, mode="bilinear"))


def _bilinear_zero(img: torch.Tensor, y: float, x: float) -> torch.Tensor:
    """torchvision's deform_conv2d sampling of (C, H, W) at (y, x): corners outside read 0."""
    h, w = img.shape[-2:]
    if y <= -1 or y >= h or x <= -1 or x >= w:
        return torch.zeros(img.shape[0], dtype=img.dtype)
    y0, x0 = math.floor(y), math.floor(x)
    out = torch.zeros(img.shape[0], dtype=img.dtype)
    for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
            if 0 <= yy < h and 0 <= xx < w:
                out = out + wy * wx * img[:, yy, xx]
    return out


def _deform_reference(x, offset, weight, bias):
    b, c, h, w = x.shape
    out = torch.zeros(b, weight.shape[0], h, w, dtype=x.dtype)
    for n in range(b):
        for i in range(h):
            for j in range(w):
                dy, dx = float(offset[n, 0, i, j]), float(offset[n, 1, i, j])
                acc = bias.clone()
                for ky in range(3):
                    for kx in range(3):
                        s = _bilinear_zero(x[n], i + ky - 1 + dy, j + kx - 1 + dx)
                        acc = acc + weight[:, :, ky, kx] @ s
                out[n, :, i, j] = acc
    return out


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", [1, 2])
def test_deform_conv_shared_offset_matches_the_definition(dtype, batch):
    g = torch.Generator().manual_seed(batch)
    x = torch.randn(batch, 2, 4, 5, dtype=dtype, generator=g)
    offset = 1.5 * torch.randn(batch, 2, 4, 5, dtype=dtype, generator=g)  # reaches outside the map too
    weight, bias = torch.randn(3, 2, 3, 3, dtype=dtype, generator=g), torch.randn(3, dtype=dtype, generator=g)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(deform_conv_shared_offset(x, offset, weight, bias),
                               _deform_reference(x, offset, weight, bias), atol=tol, rtol=tol)


def test_deform_conv_with_zero_offset_is_a_plain_conv():
    g = torch.Generator().manual_seed(3)
    x, w, b = torch.randn(2, 4, 6, 7, generator=g), torch.randn(5, 4, 3, 3, generator=g), torch.randn(5, generator=g)
    torch.testing.assert_close(deform_conv_shared_offset(x, torch.zeros(2, 2, 6, 7), w, b),
                               F.conv2d(x, w, b, padding=1), atol=1e-5, rtol=1e-5)


def test_deform_conv_matches_torchvision_where_installed():
    ops = pytest.importorskip("torchvision.ops", reason="torchvision not installed (the released code's deform_conv2d)")
    g = torch.Generator().manual_seed(4)
    x, off = torch.randn(2, 3, 8, 9, generator=g), 2 * torch.randn(2, 2, 8, 9, generator=g)
    w, b = torch.randn(4, 3, 3, 3, generator=g), torch.randn(4, generator=g)
    want = ops.deform_conv2d(x, off.repeat(1, 9, 1, 1), w, b, padding=1)  # the offset repeated per tap
    torch.testing.assert_close(deform_conv_shared_offset(x, off, w, b), want, atol=1e-5, rtol=1e-5)


def test_warp_valid_moves_pixels_and_zeroes_what_leaves_the_image():
    img = torch.arange(20.0).view(1, 1, 4, 5)
    flow = torch.zeros(1, 2, 4, 5)
    flow[:, 1] = 1.0  # channel 1 is horizontal: read one pixel to the right
    out = warp_valid(img, flow)
    torch.testing.assert_close(out[..., :4], img[..., 1:])
    assert torch.all(out[..., 4] == 0)  # the sample at x = 5 is outside
    flow[:, 1] = 0.5
    out = warp_valid(img, flow)
    torch.testing.assert_close(out[..., :4], img[..., :4] + 0.5)
    assert torch.all(out[..., 4] == 0)  # half a sample outside is invalid, not half-dark


def test_released_preset_builds_the_released_sizes_and_depends_on_its_input():
    cfg = model_config("released", overrides=["input_size=[192,256]"])
    net = build_model(cfg).eval()
    enc = net.encoder
    assert enc.out_channels == 102 and enc.stage1.estimators[-1].mask is None
    assert all(e.mask is None for e in enc.stage2.estimators) and len(enc.stage2.deforms) == 5
    x = torch.rand(2, 6, 192, 256, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = net.encoder(x)
        assert out.shape == (2, 102, 48, 64)
        swapped = net.encoder(torch.cat((x[:, 3:], x[:, :3]), 1))
    assert (out - swapped).abs().max() > 1e-3  # the map sees the frames, in order


def test_variant_maskflownet_needs_two_stages():
    from xvo.errors import InputError

    with pytest.raises(InputError, match="stages: 2"):
        model_config("released", overrides=["encoder.stages=1"])
