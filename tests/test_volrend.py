"""Log-space compositing: exactness, extreme densities and intervals, dtype agreement, gradients."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from codesign.render.volrend import add_density_noise, composite, render_weights
from tests.conftest import TOL
from tests._unchecked import unchecked


def _rand_case(R=5, S=7, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    sigma = torch.rand(R, S, generator=g, dtype=dtype) * 20
    rgb = torch.rand(R, S, 3, generator=g, dtype=dtype)
    t = torch.cumsum(torch.rand(R, S + 1, generator=g, dtype=dtype) * 0.2 + 0.01, dim=-1)
    return sigma, rgb, t


def test_constant_density_matches_beer_lambert(dtype):
    sigma = torch.full((3, 10), 2.5, dtype=dtype)
    rgb = torch.ones(3, 10, 3, dtype=dtype) * torch.tensor([0.2, 0.4, 0.6], dtype=dtype)
    t = torch.linspace(1.0, 2.0, 11, dtype=dtype).expand(3, 11)
    out = composite(sigma, rgb, t, background=torch.tensor([1.0, 1.0, 1.0], dtype=dtype))
    alpha = 1 - math.exp(-2.5 * 1.0)
    atol, rtol = TOL[dtype]
    torch.testing.assert_close(out["opacity"], torch.full((3,), alpha, dtype=dtype), atol=atol, rtol=rtol)
    expect = torch.tensor([0.2, 0.4, 0.6], dtype=dtype) * alpha + (1 - alpha)
    torch.testing.assert_close(out["rgb"], expect.expand(3, 3), atol=atol, rtol=rtol)


def test_edges_and_deltas_agree():
    sigma, rgb, t = _rand_case()
    a = composite(sigma, rgb, t)
    mids = 0.5 * (t[:, 1:] + t[:, :-1])
    b = composite(sigma, rgb, t[:, 1:] - t[:, :-1], midpoints=mids)
    for k in ("rgb", "depth", "opacity", "weights"):
        torch.testing.assert_close(a[k], b[k])


@pytest.mark.parametrize("sig", [1e3, 1e6])
@pytest.mark.parametrize("delta", [1e-6, 1e-3, 1.0])
def test_extreme_density_and_tiny_intervals(sig, delta, dtype):
    S = 64
    sigma = torch.full((2, S), sig, dtype=dtype)
    sigma[1, : S // 2] = 0.0  # second ray: empty first half, dense second half
    t = (torch.arange(S + 1, dtype=dtype) * delta).expand(2, S + 1)
    rgb = torch.rand(2, S, 3, dtype=dtype)
    out = composite(sigma, rgb, t, background=torch.zeros(3, dtype=dtype))
    w = out["weights"]
    assert torch.isfinite(w).all() and torch.isfinite(out["rgb"]).all() and torch.isfinite(out["depth"]).all()
    assert (w >= 0).all() and (w <= 1).all()
    assert (out["opacity"] <= 1.0).all()
    expect = 1.0 - math.exp(-sig * delta * S / 2)
    assert float(out["opacity"][1]) == pytest.approx(expect, rel=1e-4, abs=1e-6)
    # Telescoping: opacity = 1 - T_final exactly as maths says, for any magnitude.
    assert float(out["opacity"][0]) == pytest.approx(1.0 - math.exp(-sig * delta * S), rel=1e-4, abs=1e-6)


def test_huge_density_puts_all_weight_on_first_sample():
    sigma = torch.full((1, 8), 1e6)
    t = torch.linspace(0, 1, 9)[None]
    w, T = render_weights(sigma, t[:, 1:] - t[:, :-1])
    assert float(w[0, 0]) == 1.0 and float(w[0, 1:].sum()) == 0.0
    assert float(T[0, 0]) == 1.0


def test_float32_and_float64_agree_on_values_and_gradients():
    s64, c64, t64 = _rand_case(R=16, S=32)
    outs, grads = {}, {}
    for dt in (torch.float32, torch.float64):
        s = s64.to(dt).requires_grad_(True)
        c = c64.to(dt).requires_grad_(True)
        out = composite(s, c, t64.to(dt), background=torch.tensor([0.3, 0.5, 0.7], dtype=dt))
        loss = (out["rgb"] ** 2).sum() + out["depth"].sum() + out["opacity"].sum()
        gs, gc = torch.autograd.grad(loss, (s, c))
        outs[dt] = out
        grads[dt] = (gs, gc)
    # float32 has ~1e-7 relative precision; after cumulative sums over 32 samples the stated tolerance is 1e-5.
    for k in ("rgb", "depth", "opacity", "weights"):
        torch.testing.assert_close(outs[torch.float32][k].double(), outs[torch.float64][k], atol=1e-5, rtol=1e-5)
    for g32, g64 in zip(grads[torch.float32], grads[torch.float64]):
        torch.testing.assert_close(g32.double(), g64, atol=1e-4, rtol=1e-4)


def test_gradcheck_float64():
    sigma, rgb, t = _rand_case(R=3, S=5)
    sigma.requires_grad_(True)
    rgb.requires_grad_(True)
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64, requires_grad=True)

    def f(s, c, b):
        out = composite(s, c, t, background=b)
        return out["rgb"], out["depth"], out["opacity"]

    assert torch.autograd.gradcheck(f, (sigma, rgb, bg))


def test_gradients_finite_at_extremes():
    sigma = torch.tensor([[1e6, 1e6, 0.0, 1e-8]], dtype=torch.float32, requires_grad=True)
    rgb = torch.rand(1, 4, 3, requires_grad=True)
    t = torch.tensor([[0.0, 1e-6, 2e-6, 1.0, 2.0]])
    out = composite(sigma, rgb, t, background=torch.ones(3))
    (out["rgb"].sum() + out["depth"].sum()).backward()
    assert torch.isfinite(sigma.grad).all() and torch.isfinite(rgb.grad).all()


def test_per_ray_background():
    sigma = torch.zeros(2, 4)
    rgb = torch.rand(2, 4, 3)
    t = torch.linspace(0, 1, 5).expand(2, 5)
    bg = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    out = composite(sigma, rgb, t, background=bg)
    torch.testing.assert_close(out["rgb"], bg)
    assert torch.equal(out["opacity"], torch.zeros(2))
    assert torch.equal(out["depth"], torch.zeros(2))


def test_bad_shapes_raise():
    with unchecked(), pytest.raises(ValueError, match="rgb must be"):
        composite(torch.zeros(2, 4), torch.zeros(2, 4), torch.zeros(2, 5))
    with unchecked(), pytest.raises(ValueError, match="t must be"):
        composite(torch.zeros(2, 4), torch.zeros(2, 4, 3), torch.zeros(2, 7))
    with unchecked(), pytest.raises(ValueError, match="background"):
        composite(torch.zeros(2, 4), torch.zeros(2, 4, 3), torch.zeros(2, 5), background=torch.zeros(4))


def test_density_noise_is_seeded_nonnegative_and_off_at_zero():
    sigma = torch.rand(100)
    assert add_density_noise(sigma, 0.0) is sigma
    a = add_density_noise(sigma, 1.0, torch.Generator().manual_seed(3))
    b = add_density_noise(sigma, 1.0, torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and (a >= 0).all() and not torch.equal(a, sigma)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(0.0, 1e6, allow_nan=False), min_size=1, max_size=24),
    st.floats(1e-6, 1.0),
    st.sampled_from([torch.float32, torch.float64]),
)
def test_property_weights_in_unit_interval_and_sum_at_most_one(sigmas, delta, dt):
    S = len(sigmas)
    sigma = torch.tensor([sigmas], dtype=dt)
    deltas = torch.full((1, S), delta, dtype=dt)
    w, T = render_weights(sigma, deltas)
    assert torch.isfinite(w).all() and torch.isfinite(T).all()
    assert (w >= 0).all() and (w <= 1).all()
    # Rounding of S terms can exceed 1 by a few ulps at most.
    assert float(w.sum()) <= 1.0 + S * torch.finfo(dt).eps
    assert (T[:, 1:] <= T[:, :-1]).all()
