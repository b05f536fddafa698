"""Tests for the perturbation field: exact zero at init, bit-identical renders, bounded finite updates."""

from __future__ import annotations

import math

import pytest
import torch

from codesign.fields.perturbation import (PerturbationField, PerturbationGrid, PerturbationSchedule, PerturbedField,
                                          apply_delta, apply_density_delta)
from codesign.geometry.camera import invert_pose, pixel_rays
from codesign.render.renderer import RenderSettings, render_rays
from tests._fields_standin import AABB, Ball, make_frame
from tests._unchecked import unchecked


def _rays():
    f = make_frame(24, 20)
    o, d = pixel_rays(f.K, invert_pose(f.obj2cam))
    return o.reshape(-1, 3), d.reshape(-1, 3)


@pytest.mark.parametrize("decoder", ["mlp", "linear"])
@pytest.mark.parametrize("mode", ["colour", "density", "both"])
def test_step0_render_bit_identical_with_gradients(decoder, mode):
    base = Ball().requires_grad_(False)
    pert = PerturbationField(AABB, mode=mode, grid=PerturbationGrid(decoder=decoder, base_resolution=4, levels=2))
    o, d = _rays()
    kw = dict(near=0.1, far=3.0, aabb=AABB, n_samples=32)
    ref = render_rays(o, d, base, RenderSettings(**kw))
    out = render_rays(o, d, PerturbedField(base, pert), RenderSettings(**kw))
    assert torch.equal(out["rgb"], ref["rgb"]) and torch.equal(out["opacity"], ref["opacity"])
    loss = (out["rgb"] * torch.linspace(-1, 1, 3)).sum() + out["opacity"].sum()
    loss.backward()
    grads = [p.grad for p in pert.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_zero_outside_region_and_aabb():
    box = torch.tensor([[0.0, -0.3, -0.3], [0.3, 0.3, 0.3]])
    pert = PerturbationField(AABB, region=box, grid=PerturbationGrid(decoder="linear", base_resolution=4, levels=1))
    with torch.no_grad():
        pert.grids[0].fill_(1.0)
    x = torch.tensor([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.5, 0.0, 0.0]])
    drgb = pert.delta_rgb(x)
    assert torch.all(drgb[0] == 1.0) and torch.all(drgb[1:] == 0.0)
    callable_region = PerturbationField(AABB, region=lambda p: (p[:, 1] > 0).float(),
                                        grid=PerturbationGrid(decoder="linear", levels=1))
    with torch.no_grad():
        callable_region.grids[0].fill_(1.0)
    y = torch.tensor([[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]])
    assert callable_region.delta_rgb(y)[:, 0].tolist() == [1.0, 0.0]


def test_view_independent_colour():
    pert = PerturbationField(AABB, grid=PerturbationGrid(base_resolution=4, levels=2))
    torch.nn.init.normal_(pert.mlp[-1].weight)
    x = torch.rand(10, 3) * 0.4 - 0.2
    a = pert(x, torch.tensor([[0.0, 0.0, 1.0]]).expand(10, 3))[1]
    b = pert(x, torch.tensor([[1.0, 0.0, 0.0]]).expand(10, 3))[1]
    assert torch.equal(a, b) and a.abs().sum() > 0


def test_apply_delta_bounds_identity_and_slope():
    rgb = torch.tensor([[0.0, 0.5, 1.0], [0.2, 0.9, 0.999]], dtype=torch.float64)
    assert torch.equal(apply_delta(rgb, torch.zeros_like(rgb)), rgb)
    assert torch.equal(apply_delta(rgb, -torch.zeros_like(rgb)), rgb)
    for big in (1e3, -1e3, 1e30, -1e30, math.inf, -math.inf):
        out = apply_delta(rgb, torch.full_like(rgb, big))
        assert torch.isfinite(out).all() and out.min() >= 0 and out.max() <= 1
    assert torch.all(apply_delta(rgb, torch.full_like(rgb, 1e30)) == 1.0)
    # No dead gradient at Δ = 0, black and white included.
    delta = torch.zeros_like(rgb, requires_grad=True)
    apply_delta(rgb, delta).sum().backward()
    assert torch.all(delta.grad >= 0.5)


def test_density_delta_bounded():
    s = torch.tensor([0.0, 1.0, 1e4])
    assert torch.equal(apply_density_delta(s, torch.zeros(3), math.log(4)), s)
    big = apply_density_delta(s, torch.full((3,), 1e9), math.log(4))
    torch.testing.assert_close(big, 4 * s)
    assert apply_density_delta(s, torch.full((3,), -1e9), math.log(4))[0] == 0.0


def test_coarse_to_fine_window():
    pert = PerturbationField(AABB, grid=PerturbationGrid(levels=3),
                             schedule=PerturbationSchedule(coarse_to_fine=True, c2f_end=0.5))
    assert pert.window.tolist() == [1.0, 0.0, 0.0]
    pert.set_progress(0.375)  # alpha = 1.5: level 1 open, level 2 half way
    assert pert.window[1] == 1.0 and pert.window[2].item() == pytest.approx(0.5)
    pert.set_progress(0.5)
    assert pert.window.tolist() == [1.0, 1.0, 1.0]
    pert.set_progress(1.0)
    assert pert.window.tolist() == [1.0, 1.0, 1.0]
    # A closed level contributes nothing: output depends only on level 0 at progress 0.
    pert.set_progress(0.0)
    torch.nn.init.normal_(pert.mlp[-1].weight)
    x = torch.rand(8, 3) * 0.4 - 0.2
    before = pert.delta_rgb(x)
    with torch.no_grad():
        pert.grids[2].add_(1.0)
    assert torch.equal(pert.delta_rgb(x), before)
    always_open = PerturbationField(AABB, grid=PerturbationGrid(levels=3))
    always_open.set_progress(0.0)
    assert always_open.window.tolist() == [1.0, 1.0, 1.0]


def test_density_method_and_bad_input():
    base = Ball()
    field = PerturbedField(base, PerturbationField(AABB, mode="density"))
    x = torch.rand(6, 3) * 0.2
    assert torch.equal(field.density(x), base.density(x))
    with pytest.raises(ValueError, match="aabb"):
        PerturbationField(torch.zeros(2, 3))
    with unchecked(), pytest.raises(ValueError, match=r"\(N, 3\)"):
        PerturbationField(AABB)(torch.zeros(4))


def test_record_and_no_base_grad():
    base = Ball()
    field = PerturbedField(base, PerturbationField(AABB), base_grad=False, record=True)
    x = torch.rand(5, 3) * 0.2
    s, c = field(x, torch.nn.functional.normalize(torch.ones(5, 3), dim=-1))
    assert field.last_delta is not None and field.last_delta[1].shape == (5, 3)
    assert not s.requires_grad


@pytest.mark.parametrize("mode", ["colour", "both"])
def test_huge_delta_render_stays_finite_and_bounded(mode):
    base = Ball().requires_grad_(False)
    pert = PerturbationField(AABB, mode=mode, grid=PerturbationGrid(decoder="linear", base_resolution=4, levels=2))
    with torch.no_grad():
        for g in pert.grids:
            g.fill_(1e30)
    o, d = _rays()
    out = render_rays(o, d, PerturbedField(base, pert), RenderSettings(near=0.1, far=3.0, aabb=AABB, n_samples=32))
    assert torch.isfinite(out["rgb"]).all() and torch.isfinite(out["opacity"]).all()
    assert out["rgb"].max() <= 1.0 + 1e-6 and out["opacity"].max() <= 1.0 + 1e-6  # Σw rounds by an ulp


def test_step0_bit_identical_float64(dtype):
    base = Ball().to(dtype).requires_grad_(False)
    pert = PerturbationField(AABB, grid=PerturbationGrid(base_resolution=4, levels=2))
    o, d = _rays()
    o, d = o.to(dtype), d.to(dtype)
    kw = dict(near=0.1, far=3.0, aabb=AABB.to(dtype), n_samples=16)
    ref = render_rays(o, d, base, RenderSettings(**kw))["rgb"]
    out = render_rays(o, d, PerturbedField(base, pert), RenderSettings(**kw))["rgb"]
    assert out.dtype == dtype and torch.equal(out, ref)


def test_step0_bit_identical_on_the_real_grid_field():
    from codesign.fields.grid import GridField, GridMLPSpec, GridSpec

    base = GridField(aabb=AABB, grid=GridSpec(n_levels=2, finest_res=16, log2_table_size=12, backend="torch"),
                     mlp=GridMLPSpec(hidden=16))
    base.requires_grad_(False)
    pert = PerturbationField(AABB, grid=PerturbationGrid(base_resolution=4, levels=2))
    o, d = _rays()
    kw = dict(near=0.1, far=3.0, aabb=AABB, n_samples=16)
    ref = render_rays(o, d, base, RenderSettings(**kw))
    out = render_rays(o, d, PerturbedField(base, pert), RenderSettings(**kw))
    assert torch.equal(out["rgb"], ref["rgb"]) and torch.equal(out["depth"], ref["depth"])
    out["rgb"].sum().backward()
    assert pert.mlp[-1].weight.grad.abs().sum() > 0


def test_deterministic_by_seed():
    torch.manual_seed(1)
    a = PerturbationField(AABB, seed=3)
    torch.manual_seed(2)
    b = PerturbationField(AABB, seed=3)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
