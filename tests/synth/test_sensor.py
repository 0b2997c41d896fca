"""The sensor model: exact tone curve when off, deterministic effects when on."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xvo.synth.sensor import Sensor, blur, to_uint8, tone


@pytest.mark.parametrize("sigma", [0.5, 1.3])
def test_blur_matches_scipy_gaussian(sigma):
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(0)
    img = rng.random((17, 23, 3)).astype(np.float32)
    ours = blur(torch.from_numpy(img), sigma).numpy()
    ref = np.stack([gaussian_filter(img[..., c], sigma, mode="nearest", truncate=np.ceil(2.5 * sigma) / sigma)
                    for c in range(3)], -1)
    np.testing.assert_allclose(ours, ref, atol=2e-5)


def test_effects_off_is_the_plain_tone_curve():
    lin = torch.rand(12, 20, 3) * 2
    s = Sensor(12, 20, seed=3, effects=False)
    np.testing.assert_array_equal(s(lin, 0), to_uint8(tone(lin)))
    np.testing.assert_array_equal(s(lin, 5), s(lin, 0))  # no frame-to-frame change


def test_effects_deterministic_and_noisy():
    lin = torch.full((30, 40, 3), 0.3)
    flow = torch.zeros(30, 40, 2)
    a = Sensor(30, 40, seed=3, night=True, rain=True)(lin, 2, flow)
    b = Sensor(30, 40, seed=3, night=True, rain=True)(lin, 2, flow)
    c = Sensor(30, 40, seed=3, night=True, rain=True)(lin, 3, flow)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)  # fresh noise every frame
    assert a.std() > 1.0 and a.dtype == np.uint8
