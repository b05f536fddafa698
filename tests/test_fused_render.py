"""The renderer's C++ training path (codesign.render.fused) against the pure-PyTorch path it replaces."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from codesign.extensions import load_render_ext, render_ext_error
from codesign.fields import GridField, GridSpec
from codesign.render import OccupancyGrid, RenderSettings, render_rays
from codesign.render import fused as fused_mod
from codesign.render.fused import composite_packed, fused_bins, fused_render_applies, fused_rendering
from codesign.render.occupancy import dilate
from codesign.render.renderer import _positions
from codesign.render.sampling import stratified_bins
from codesign.render.volrend import composite

pytestmark = pytest.mark.skipif(load_render_ext() is None, reason=f"C++ render kernel unavailable: {render_ext_error()}")

AABB = torch.tensor([[-1.0, -0.5, -1.0], [1.0, 0.7, 1.0]])


def _rays(R: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(R, 3, generator=g)
    o = 3.0 * o / o.norm(dim=-1, keepdim=True)
    d = -o + 0.6 * torch.randn(R, 3, generator=g)
    d = d / d.norm(dim=-1, keepdim=True)
    return o, d


@pytest.mark.parametrize("perturb", [False, True])
@pytest.mark.parametrize("box", [AABB, None])
def test_bins_are_bit_identical_to_stratified_bins(perturb, box):
    o, d = _rays(3000)
    d[::7, 0] = 0.0  # rays parallel to a slab, inside and outside it
    d[::13] = 0.0  # no direction at all: a miss
    o[::26, 1] = 0.7  # origins on a face
    for near, far in ((0.0, 1e6), (0.1, 3.0), (torch.rand(3000), torch.rand(3000) + 2.0)):
        a = stratified_bins(o, d, near=near, far=far, n_samples=48, aabb=box, perturb=perturb,
                            generator=torch.Generator().manual_seed(3))
        b = fused_bins(o, d, near=near, far=far, n_samples=48, aabb=box, perturb=perturb,
                       generator=torch.Generator().manual_seed(3))
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_occupied_bins_match_the_grid_query_on_cell_boundaries():
    grid = OccupancyGrid(AABB, 8)
    grid.binary = torch.rand(8, 8, 8, generator=torch.Generator().manual_seed(1)) < 0.4
    R, S = 400, 32
    o, d = _rays(R, seed=2)
    t, _ = stratified_bins(o, d, near=0.0, far=1e6, n_samples=S, aabb=AABB, perturb=True,
                           generator=torch.Generator().manual_seed(4))
    # Axis-aligned rays whose bin centres fall exactly on cell faces (x = -1 + k/4).
    o[:50] = torch.tensor([-2.0, 0.1, 0.2])
    d[:50] = torch.tensor([1.0, 0.0, 0.0])
    t[:50] = (torch.arange(S + 1, dtype=torch.float32) * 0.125 + 0.9375)[None].expand(50, -1)
    t[50:60] = 2.0  # empty bins: never kept
    _, want = _positions(o, d, t, grid)
    got = load_render_ext().occupied_bins(o, d, t, grid.binary, grid.aabb)
    assert torch.equal(got, want) and 0 < int(got.sum()) < got.numel()


def _packed_case(R: int = 300, S: int = 24, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    deltas = torch.rand(R, S, generator=g) * 0.1
    deltas[:20] = 1e-7  # tiny intervals
    t = torch.cat([torch.zeros(R, 1), torch.cumsum(deltas, dim=1)], dim=1) + 0.5
    keep = torch.rand(R, S, generator=g) < 0.4
    keep[20:30] = False  # empty rays: opacity 0, the depth's floor
    sigma = torch.rand(R, S, generator=g) * 30.0
    sigma[30:40] = 1e6  # opaque at the first sample
    flat = torch.nonzero(keep.reshape(-1)).squeeze(-1)
    flat = flat[torch.randperm(flat.numel(), generator=g)]  # any order: the kernel sorts each ray's samples
    pick = torch.nonzero(torch.rand(flat.numel(), generator=g) < 0.7).squeeze(-1)  # some samples without colour
    return t, sigma.reshape(-1)[flat], flat, torch.rand(pick.numel(), 3, generator=g), pick


@pytest.mark.parametrize("bg_kind", ["none", "one", "rays"])
def test_composite_packed_matches_composite_in_values_and_gradients(bg_kind):
    t, sig_p, flat, rgb_p, pick = _packed_case()
    R, S = t.shape[0], t.shape[1] - 1
    bg = {"none": None, "one": torch.tensor([0.2, 0.5, 0.9]), "rays": torch.rand(R, 3)}[bg_kind]
    g_out = [torch.randn(R, 3), torch.randn(R), torch.randn(R)]

    def run(packed: bool, dtype: torch.dtype):
        s = sig_p.to(dtype).requires_grad_(True)
        c = rgb_p.to(dtype).requires_grad_(True)
        b = None if bg is None else bg.to(dtype).requires_grad_(True)
        if packed:
            out = composite_packed(t, s, flat, c, pick, b, dense_weights=True)
        else:
            dense_s = torch.zeros(R * S, dtype=dtype).index_put((flat,), s).reshape(R, S)
            dense_c = torch.zeros(R * S, 3, dtype=dtype).index_put((flat[pick],), c).reshape(R, S, 3)
            out = composite(dense_s, dense_c, t.to(dtype), background=b)
        loss = sum((o * g.to(dtype)).sum() for o, g in zip((out["rgb"], out["depth"], out["opacity"]), g_out))
        grads = torch.autograd.grad(loss, [s, c] + ([] if b is None else [b]))
        return [out[k].detach() for k in ("rgb", "depth", "opacity", "weights")], grads

    exact_v, exact_g = run(False, torch.float64)
    pure_v, pure_g = run(False, torch.float32)
    got_v, got_g = run(True, torch.float32)
    for e, p, g in zip(exact_v + list(exact_g), pure_v + list(pure_g), got_v + list(got_g)):
        err_pure = float((p.double() - e).abs().max())
        err_got = float((g.double() - e).abs().max())
        assert err_got <= 4 * err_pure + 1e-6 * float(e.abs().max()) + 1e-7, (err_got, err_pure)
        assert torch.isfinite(g).all()


def _field() -> GridField:
    torch.manual_seed(0)
    f = GridField(aabb=AABB, grid=GridSpec(finest_res=32, log2_table_size=12))
    with torch.no_grad():
        for p in f.parameters():
            p.add_(0.5 * torch.randn_like(p))
    return f


def _render(field, o, d, fused: bool, rays_grad: bool = True, **kw):
    field.zero_grad(set_to_none=True)
    o, d = o.clone().requires_grad_(rays_grad), d.clone().requires_grad_(rays_grad)
    settings = RenderSettings(near=0.0, far=1e6, aabb=AABB, n_samples=40, **kw)
    with fused_rendering(fused):
        out = render_rays(o, d, field, settings, perturb=True, generator=torch.Generator().manual_seed(5))
    loss = (out["rgb"] ** 2).sum() + 0.1 * out["depth"].sum() + out["opacity"].sum()
    loss.backward()
    grads = [p.grad.clone() for p in field.parameters()] + ([o.grad, d.grad] if rays_grad else [])
    return out, grads


@pytest.mark.parametrize("with_grid, rays_grad", [(True, True), (True, False), (False, True)])
def test_render_rays_fused_matches_the_pure_path(with_grid, rays_grad):
    field = _field()
    occ = None
    if with_grid:
        occ = OccupancyGrid(AABB, 16)
        occ.update(field.density)
        occ.binary[:, :8] = False  # carve some space so the grid matters
    o, d = _rays(512)
    bg = torch.rand(512, 3)
    a, ga = _render(field, o, d, False, rays_grad, occupancy=occ, background=bg)
    b, gb = _render(field, o, d, True, rays_grad, occupancy=occ, background=bg)
    assert int(a["n_evals"]) == int(b["n_evals"]) > 0 and int(a["n_evals_colour"]) == int(b["n_evals_colour"]) > 0
    for k in ("rgb", "depth", "opacity"):
        torch.testing.assert_close(b[k], a[k], rtol=1e-5, atol=1e-5)
    for x, y in zip(ga, gb):
        torch.testing.assert_close(y, x, rtol=1e-4, atol=1e-4 * float(x.abs().max()))


def test_fused_path_is_used_only_where_it_applies(monkeypatch):
    field = _field()
    o, d = _rays(64)
    calls = []
    real = fused_mod.evaluate_split_fused
    monkeypatch.setattr("codesign.render.renderer.evaluate_split_fused",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    settings = RenderSettings(near=0.0, far=1e6, aabb=AABB, n_samples=16)
    render_rays(o, d, field, settings)
    assert calls == [1]
    # The distortion / keypoint losses need the weights' gradient: the pure path gives it.
    out = render_rays(o, d, field, settings, return_samples=True)
    assert calls == [1] and out["weights"].requires_grad
    with fused_rendering(False):
        render_rays(o, d, field, settings)
    assert calls == [1]
    grid = OccupancyGrid(AABB, 8, contraction="linf")
    assert not fused_render_applies(o, torch.zeros(64, 17), grid, None)
    assert not fused_render_applies(o.double(), torch.zeros(64, 17, dtype=torch.float64), None, None)
    assert not fused_render_applies(o, torch.zeros(64, 17), None, torch.rand(2, 3))  # a bad background: pure path
    monkeypatch.setattr(fused_mod, "_ext", lambda: None)  # no C++ build: the pure path, same API
    assert fused_bins(o, d, near=0.0, far=1.0, n_samples=8) is None
    out = render_rays(o, d, field, settings)
    assert calls == [1] and out["rgb"].shape == (64, 3)


def test_dilate_is_the_3x3x3_max_filter():
    for r, p in ((2, 0.3), (5, 0.05), (17, 0.1), (17, 0.8)):
        occ = torch.rand(r, r, r, generator=torch.Generator().manual_seed(r)) < p
        want = F.max_pool3d(occ.float()[None, None], kernel_size=3, stride=1, padding=1)[0, 0] > 0
        assert torch.equal(dilate(occ), want)


def test_composite_packed_refuses_bins_outside_the_rays_or_given_twice():
    t = torch.linspace(0.0, 1.0, 9).expand(2, -1).contiguous()
    sig, rgb, none = torch.ones(2), torch.rand(0, 3), torch.empty(0, dtype=torch.long)
    with pytest.raises(RuntimeError, match="outside the rays"):
        composite_packed(t, sig, torch.tensor([3, 16]), rgb, none)
    with pytest.raises(RuntimeError, match="given twice"):
        composite_packed(t, sig, torch.tensor([3, 3]), rgb, none)
    out = composite_packed(t, sig, torch.tensor([3, 9]), rgb, none)  # ray 0 bin 3, ray 1 bin 1
    assert torch.allclose(out["opacity"], torch.full((2,), 1.0 - float(torch.exp(torch.tensor(-0.125)))))


def test_single_pass_fields_composite_in_cpp_too():
    """A plain callable (no feature/rgb: the perturbed field, the vanilla NeRF) is composited by the same kernel,
    to float32 rounding of the pure path, with the same gradients."""
    field = _field()
    plain = lambda x, d: field(x, d)  # noqa: E731 - hides feature/rgb: the single-pass path
    o, d = _rays(256)
    a, ga = _render(field, o, d, False, split_colour=False)
    b, gb = _render(field, o, d, True, split_colour=False)
    with fused_rendering(True):
        c = render_rays(o, d, plain, RenderSettings(near=0.0, far=1e6, aabb=AABB, n_samples=40), perturb=True,
                        generator=torch.Generator().manual_seed(5))
    for k in ("rgb", "depth", "opacity"):
        torch.testing.assert_close(b[k], a[k], rtol=1e-5, atol=1e-5)
        assert torch.equal(c[k], b[k])
    for x, y in zip(ga, gb):
        torch.testing.assert_close(y, x, rtol=1e-4, atol=1e-4 * float(x.abs().max()))


def test_environment_switch_selects_the_pure_path_for_a_whole_process():
    import os
    import subprocess
    import sys

    code = ("import torch; from codesign.render.fused import fused_render_applies as f; "
            "print(f(torch.zeros(4, 3), torch.zeros(4, 9), None, None))")
    for value, want in (("torch", "False"), ("fused", "True")):
        env = dict(os.environ, CODESIGN_RENDER_KERNEL=value)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        assert out.stdout.strip() == want
