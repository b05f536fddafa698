"""Tests for codesign.colour: sRGB/linear/Lab round trips and CIEDE2000 against skimage and Sharma's data."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from skimage.color import deltaE_ciede2000, rgb2lab

from codesign.colour import delta_e2000, delta_e2000_rgb, lab_to_rgb, linear_to_srgb, rgb_to_lab, srgb_to_linear

# Sharma, Wu, Dalal (2005), Table 1: (L1, a1, b1, L2, a2, b2, dE00).
SHARMA = [
    (50.0000, 2.6772, -79.7751, 50.0000, 0.0000, -82.7485, 2.0425),
    (50.0000, 3.1571, -77.2803, 50.0000, 0.0000, -82.7485, 2.8615),
    (50.0000, 2.8361, -74.0200, 50.0000, 0.0000, -82.7485, 3.4412),
    (50.0000, -1.3802, -84.2814, 50.0000, 0.0000, -82.7485, 1.0000),
    (50.0000, -1.1848, -84.8006, 50.0000, 0.0000, -82.7485, 1.0000),
    (50.0000, -0.9009, -85.5211, 50.0000, 0.0000, -82.7485, 1.0000),
    (50.0000, 0.0000, 0.0000, 50.0000, -1.0000, 2.0000, 2.3669),
    (50.0000, -1.0000, 2.0000, 50.0000, 0.0000, 0.0000, 2.3669),
    (50.0000, 2.4900, -0.0010, 50.0000, -2.4900, 0.0009, 7.1792),
    (50.0000, 2.4900, -0.0010, 50.0000, -2.4900, 0.0010, 7.1792),
    (50.0000, 2.4900, -0.0010, 50.0000, -2.4900, 0.0011, 7.2195),
    (50.0000, 2.4900, -0.0010, 50.0000, -2.4900, 0.0012, 7.2195),
    (50.0000, -0.0010, 2.4900, 50.0000, 0.0009, -2.4900, 4.8045),
    (50.0000, -0.0010, 2.4900, 50.0000, 0.0010, -2.4900, 4.8045),
    (50.0000, -0.0010, 2.4900, 50.0000, 0.0011, -2.4900, 4.7461),
    (50.0000, 2.5000, 0.0000, 50.0000, 0.0000, -2.5000, 4.3065),
    (50.0000, 2.5000, 0.0000, 73.0000, 25.0000, -18.0000, 27.1492),
    (50.0000, 2.5000, 0.0000, 61.0000, -5.0000, 29.0000, 22.8977),
    (50.0000, 2.5000, 0.0000, 56.0000, -27.0000, -3.0000, 31.9030),
    (50.0000, 2.5000, 0.0000, 58.0000, 24.0000, 15.0000, 19.4535),
    (50.0000, 2.5000, 0.0000, 50.0000, 3.1736, 0.5854, 1.0000),
    (50.0000, 2.5000, 0.0000, 50.0000, 3.2972, 0.0000, 1.0000),
    (50.0000, 2.5000, 0.0000, 50.0000, 1.8634, 0.5757, 1.0000),
    (50.0000, 2.5000, 0.0000, 50.0000, 3.2592, 0.3350, 1.0000),
    (60.2574, -34.0099, 36.2677, 60.4626, -34.1751, 39.4387, 1.2644),
    (63.0109, -31.0961, -5.8663, 62.8187, -29.7946, -4.0864, 1.2630),
    (61.2901, 3.7196, -5.3901, 61.4292, 2.2480, -4.9620, 1.8731),
    (35.0831, -44.1164, 3.7933, 35.0232, -40.0716, 1.5901, 1.8645),
    (22.7233, 20.0904, -46.6940, 23.0331, 14.9730, -42.5619, 2.0373),
    (36.4612, 47.8580, 18.3852, 36.2715, 50.5065, 21.2231, 1.4146),
    (90.8027, -2.0831, 1.4410, 91.1528, -1.6435, 0.0447, 1.4441),
    (90.9257, -0.5406, -0.9208, 88.6381, -0.8985, -0.7239, 1.5381),
    (6.7747, -0.2908, -2.4247, 5.8714, -0.0985, -2.2286, 0.6377),
    (2.0776, 0.0795, -1.1350, 0.9033, -0.0636, -0.5514, 0.9082),
]


def test_sharma_table():
    t = torch.tensor(SHARMA, dtype=torch.float64)
    got = delta_e2000(t[:, :3], t[:, 3:6])
    torch.testing.assert_close(got, t[:, 6], atol=5e-5, rtol=0)
    # The formula is symmetric in its two colours (Sharma's note).
    torch.testing.assert_close(delta_e2000(t[:, 3:6], t[:, :3]), t[:, 6], atol=5e-5, rtol=0)


def test_matches_skimage_on_random_colours(dtype):
    g = torch.Generator().manual_seed(1)
    rgb1 = torch.rand(500, 3, generator=g, dtype=torch.float64)
    rgb2 = (rgb1 + 0.3 * torch.randn(500, 3, generator=g, dtype=torch.float64)).clamp(0, 1)
    ref = deltaE_ciede2000(rgb2lab(rgb1.numpy()), rgb2lab(rgb2.numpy()))
    got = delta_e2000_rgb(rgb1.to(dtype), rgb2.to(dtype))
    tol = 1e-3 if dtype == torch.float32 else 1e-7
    np.testing.assert_allclose(got.double().numpy(), ref, atol=tol)


def test_lab_matches_skimage_and_round_trips(dtype):
    rgb = torch.rand(4, 5, 3, dtype=dtype)
    lab = rgb_to_lab(rgb)
    np.testing.assert_allclose(lab.double().numpy(), rgb2lab(rgb.double().numpy()), atol=2e-3)
    torch.testing.assert_close(lab_to_rgb(lab), rgb, atol=1e-4, rtol=0)
    torch.testing.assert_close(linear_to_srgb(srgb_to_linear(rgb)), rgb, atol=1e-5, rtol=0)


def test_channel_dim_first():
    img = torch.rand(2, 3, 4, 5)
    a = delta_e2000_rgb(img, img.flip(-1), dim=1)
    b = delta_e2000_rgb(img.permute(0, 2, 3, 1), img.flip(-1).permute(0, 2, 3, 1))
    assert a.shape == (2, 4, 5)
    torch.testing.assert_close(a, b)


@pytest.mark.parametrize(
    "colour", [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.5, 0.5], [0.2, 0.7, 0.1]], ids=["black", "white", "grey", "green"]
)
@pytest.mark.parametrize("offset", [0.0, 1e-6])
def test_gradient_finite_at_identical_and_near(colour, offset):
    x = torch.tensor([colour], dtype=torch.float64, requires_grad=True)
    y = (torch.tensor([colour], dtype=torch.float64) + offset).clamp(0, 1)
    d = delta_e2000_rgb(x, y)
    assert torch.isfinite(d).all()
    if offset == 0.0:
        assert d.item() == 0.0
    d.sum().backward()
    assert torch.isfinite(x.grad).all()


def test_gradcheck_generic_point():
    lab1 = torch.tensor([[50.0, 10.0, -20.0], [30.0, -5.0, 40.0]], dtype=torch.float64, requires_grad=True)
    lab2 = torch.tensor([[55.0, 12.0, -15.0], [32.0, -8.0, 35.0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(delta_e2000, (lab1, lab2))


def test_bad_shape_raises():
    with pytest.raises(ValueError, match="3 channels"):
        delta_e2000(torch.zeros(4, 2), torch.zeros(4, 2))
