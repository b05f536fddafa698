"""Tests for render/cache.py: cached frozen geometry matches a full re-render of base + Δ."""

from __future__ import annotations

import pytest
import torch

from codesign.fields.perturbation import PerturbationField, PerturbationGrid
from codesign.render.cache import FrameCache, cache_vs_full
from codesign.render.composite import render_frame
from tests._fields_standin import AABB, Ball, make_frame

RK = {"n_samples": 48, "near": 0.1, "far": 3.0, "early_stop_eps": 0.0}


def _pert(seed: int = 0) -> PerturbationField:
    p = PerturbationField(AABB, grid=PerturbationGrid(decoder="linear", base_resolution=4, levels=2))
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for grid in p.grids:
            grid.copy_(torch.randn(grid.shape, generator=g))
    return p


def test_cache_error_within_one_level_and_gradients():
    base = Ball().requires_grad_(False)
    frame = make_frame()
    rows = cache_vs_full(base, _pert(), frame, aabb=AABB, renderer_kwargs=RK, weight_eps=(1e-3, 1e-4), repeats=1)
    for r in rows:
        assert r["max_abs_err"] <= 1.0 / 255.0, r
        assert r["max_abs_err"] <= r["bound"] + 1e-5
        assert r["kept_samples"] < r["total_samples"]
    # Fewer kept samples with a larger threshold.
    assert rows[0]["kept_samples"] <= rows[1]["kept_samples"]
    pert = _pert()
    cache = FrameCache.build(base, frame, aabb=AABB, renderer_kwargs=RK)
    out = cache.render(pert.delta_rgb)
    out.image.sum().backward()
    assert all(torch.isfinite(g.grad).all() for g in pert.grids) and pert.grids[0].grad.abs().sum() > 0
    assert out.delta.shape == out.weights.shape + (3,)


def test_cache_zero_delta_equals_base_render():
    base = Ball()
    frame = make_frame(seed=1)
    cache = FrameCache.build(base, frame, aabb=AABB, renderer_kwargs=RK, weight_eps=1e-2)
    img = cache.render(lambda x: torch.zeros_like(x)).image
    ref = render_frame(base, frame, aabb=AABB, renderer_kwargs=RK).image
    torch.testing.assert_close(img, ref.detach(), atol=1e-6, rtol=0)


def test_cache_mask_mode_and_max_per_ray():
    base = Ball()
    frame = make_frame()
    cache = FrameCache.build(base, frame, aabb=AABB, renderer_kwargs=RK, mode="mask", max_per_ray=2)
    counts = torch.bincount(cache.ray, minlength=cache.box.area)
    assert counts.max() <= 2
    img = cache.render(_pert().delta_rgb).image
    outside = frame.mask == 0
    torch.testing.assert_close(img[outside], frame.background[outside])


def test_cache_empty_frame_and_bad_inputs():
    base = Ball()
    frame = make_frame(shift_x=5.0)
    cache = FrameCache.build(base, frame, aabb=AABB, renderer_kwargs=RK)
    out = cache.render(lambda x: torch.zeros_like(x))
    assert out.empty and torch.equal(out.image, frame.background)
    with pytest.raises(ValueError, match="colour-only"):
        cache_vs_full(base, PerturbationField(AABB, mode="density"), make_frame(), aabb=AABB, renderer_kwargs=RK)
    good = FrameCache.build(base, make_frame(), aabb=AABB, renderer_kwargs=RK)
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        good.render(lambda x: torch.zeros(1, 3))


@pytest.mark.parametrize("mode", ["opacity", "mask"])
def test_a_cache_cut_to_a_window_renders_the_windows_pixels(mode):
    """FrameCache.cropped: the window's pixels of every render, with a perturbation, whether the window cuts
    through the rendered box or holds it, and at the frame's edge."""
    from codesign.render.composite import PixelBox

    base = Ball()
    frame = make_frame(64, 48, shift_x=0.1, seed=2)
    cache = FrameCache.build(base, frame, aabb=AABB, renderer_kwargs=RK, mode=mode)
    pert = _pert(3)
    full = cache.render(pert.delta_rgb).image.detach()
    for win in [PixelBox(30, 10, 54, 34), PixelBox(0, 0, 64, 48), PixelBox(40, 24, 64, 48)]:
        cut = cache.cropped(win)
        assert cut.background.shape[:2] == (win.height, win.width)
        torch.testing.assert_close(cut.render(pert.delta_rgb).image.detach(), full[win.slices], atol=1e-6, rtol=0)
    inner = cache.cropped(PixelBox(30, 10, 54, 34))
    assert inner.points.shape[0] < cache.points.shape[0]  # the rays outside the window are gone
