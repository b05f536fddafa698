"""Encodings: PE layout (seed 000 eq. 1), BARF window (eq. 3), IPE -> PE as variance -> 0, frustum moments, SH."""

from __future__ import annotations

import math

import pytest
import torch

from codesign.fields.encoding import (
    IntegratedPositionalEncoding,
    PositionalEncoding,
    SphericalHarmonics,
    aabb_normalize,
    c2f_weights,
    conical_frustum_gaussian,
    pixel_radius,
)
from tests.conftest import TOL


def test_pe_matches_eq1(dtype):
    pe = PositionalEncoding(n_freqs=3)
    x = torch.tensor([[0.1, -0.4, 0.7]], dtype=dtype)
    out = pe(x)
    assert out.shape == (1, 3 + 6 * 3)
    expected = [x]
    for k in range(3):
        expected += [torch.cos(2**k * math.pi * x), torch.sin(2**k * math.pi * x)]
    atol, rtol = TOL[dtype]
    torch.testing.assert_close(out, torch.cat(expected, -1), atol=atol, rtol=rtol)
    assert PositionalEncoding(n_freqs=10).out_dim == 63 and PositionalEncoding(4).out_dim == 27
    assert PositionalEncoding(2, include_input=False)(x).shape == (1, 12)


@pytest.mark.parametrize("k", [0, 1, 3])
def test_c2f_weights_eq3(k):
    L = 5
    assert c2f_weights(k, L)[k].item() == pytest.approx(0.0, abs=1e-12)
    assert c2f_weights(k + 0.5, L)[k].item() == pytest.approx(0.5, abs=1e-12)
    assert c2f_weights(k + 1, L)[k].item() == pytest.approx(1.0, abs=1e-12)
    w = c2f_weights(k + 0.5, L)
    assert torch.all(w[:k] == 1) and torch.all(w[k + 1 :] == 0)


def test_c2f_window_scales_bands():
    pe = PositionalEncoding(n_freqs=4)
    x = torch.rand(6, 3)
    full = pe(x)
    pe.set_progress(0.0)
    closed = pe(x)
    torch.testing.assert_close(closed[:, :3], x)  # the identity block is never windowed
    assert torch.all(closed[:, 3:] == 0)
    pe.set_progress(1.5)  # band 0 fully on, band 1 at half, bands 2-3 off
    half = pe(x)
    torch.testing.assert_close(half[:, 3:9], full[:, 3:9])
    torch.testing.assert_close(half[:, 9:15], 0.5 * full[:, 9:15])
    assert torch.all(half[:, 15:] == 0)


def test_ipe_reduces_to_pe_as_variance_vanishes(dtype):
    ipe = IntegratedPositionalEncoding(n_freqs=6)
    pe = PositionalEncoding(n_freqs=6)
    mu = torch.rand(10, 3, dtype=dtype) * 2 - 1
    atol, rtol = TOL[dtype]
    torch.testing.assert_close(ipe(mu, torch.zeros_like(mu)), pe(mu), atol=atol, rtol=rtol)
    torch.testing.assert_close(ipe(mu, None), pe(mu), atol=atol, rtol=rtol)
    # Tiny variance: attenuation exp(-0.5 (2^k pi)^2 var) -> 1, so the error shrinks with var.
    err = (ipe(mu, torch.full_like(mu, 1e-12)) - pe(mu)).abs().max().item()
    assert err < 1e-6
    # Large variance kills the high bands, keeps the identity block.
    big = ipe(mu, torch.full_like(mu, 10.0))
    torch.testing.assert_close(big[:, :3], mu)
    assert big[:, 3:].abs().max() < 1e-6


def test_ipe_matches_monte_carlo():
    torch.manual_seed(1)
    ipe = IntegratedPositionalEncoding(n_freqs=3, include_input=False)
    mu = torch.tensor([[0.2, -0.3, 0.5]], dtype=torch.float64)
    var = torch.tensor([[0.01, 0.002, 0.03]], dtype=torch.float64)
    samples = mu + var.sqrt() * torch.randn(200_000, 3, dtype=torch.float64)
    mc = PositionalEncoding(n_freqs=3, include_input=False)(samples).mean(0, keepdim=True)
    torch.testing.assert_close(ipe(mu, var), mc, atol=1e-2, rtol=0)


def test_frustum_gaussian_moments_match_sampling():
    """Mean and covariance of a conical frustum against uniform samples of the frustum's volume."""
    torch.manual_seed(2)
    o = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    d = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    t0, t1, r = torch.tensor([2.0], dtype=torch.float64), torch.tensor([2.5], dtype=torch.float64), 0.05
    mean, cov = conical_frustum_gaussian(o, d, t0, t1, r)
    assert mean.shape == (1, 3) and cov.shape == (1, 3)
    # Uniform in volume: t has density ~ t^2 on [t0, t1]; radius uniform in the disc of radius r t.
    m = 400_000
    q = torch.rand(m, dtype=torch.float64)
    t = (t0**3 + q * (t1**3 - t0**3)) ** (1 / 3)
    rho = r * t * torch.rand(m, dtype=torch.float64).sqrt()
    phi = torch.rand(m, dtype=torch.float64) * 2 * math.pi
    pts = o + t[:, None] * d + torch.stack([rho * torch.cos(phi), rho * torch.sin(phi), torch.zeros_like(rho)], -1)
    # MC standard error of the mean is ~2e-4; the frustum's mean differs from the midpoint by 1.8e-2.
    torch.testing.assert_close(mean[0], pts.mean(0), atol=1e-3, rtol=0)
    assert abs(float(mean[0, 2]) - float(o[2] - 2.25)) > 1e-2
    torch.testing.assert_close(cov[0], pts.var(0), atol=0, rtol=2e-2)


def test_frustum_zero_interval_is_finite():
    o = torch.zeros(3)
    d = torch.tensor([0.0, 1.0, 0.0])
    mean, cov = conical_frustum_gaussian(o, d, torch.zeros(2), torch.zeros(2), 0.01)
    assert torch.isfinite(mean).all() and torch.isfinite(cov).all()
    assert pixel_radius(100.0) == pytest.approx(2 / (math.sqrt(12) * 100))
    with pytest.raises(ValueError, match="focal"):
        pixel_radius(0.0)


def test_spherical_harmonics_orthonormal():
    torch.manual_seed(3)
    sh = SphericalHarmonics(4)
    d = torch.nn.functional.normalize(torch.randn(400_000, 3, dtype=torch.float64), dim=-1)
    y = sh(d)
    assert y.shape == (400_000, 16)
    gram = 4 * math.pi * (y.T @ y) / d.shape[0]  # Monte-Carlo integral over the sphere
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=3e-2, rtol=0)


def test_aabb_normalize_maps_box_to_unit_cube():
    aabb = torch.tensor([[0.0, -1.0, 2.0], [1.0, 1.0, 4.0]])
    xn, inside = aabb_normalize(torch.stack([aabb[0], aabb[1], aabb.mean(0), aabb[1] + 0.1]), aabb)
    torch.testing.assert_close(xn[:3], torch.tensor([[-1.0] * 3, [1.0] * 3, [0.0] * 3]))
    assert inside.tolist() == [True, True, True, False]


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="last dim 3"):
        PositionalEncoding(4)(torch.zeros(2, 2))
    with pytest.raises(ValueError, match="var shape"):
        IntegratedPositionalEncoding(4)(torch.zeros(2, 3), torch.zeros(3, 3))
