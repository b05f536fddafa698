"""Tests for render/composite.py: projected boxes, both compositing modes, ray subsets and empty frames."""

from __future__ import annotations

import pytest
import torch

from codesign.fields.perturbation import PerturbationField, PerturbationGrid, PerturbedField
from codesign.geometry.camera import Intrinsics, invert_pose
from codesign.render.composite import PixelBox, composite_frame, object_box, render_frame
from codesign.render.renderer import RenderSettings, render_image
from tests._fields_standin import AABB, Ball, make_frame

RK = {"n_samples": 32, "near": 0.1, "far": 3.0}


def test_object_box_contains_projection_and_clips():
    f = make_frame()
    box = object_box(f.K, f.obj2cam, AABB, dilate_px=0)
    rows, cols = box.slices
    # Every mask pixel lies inside the box, and the box lies inside the image.
    assert f.mask[rows, cols].sum() == f.mask.sum() > 0
    assert 0 <= box.u0 < box.u1 <= f.K.width and 0 <= box.v0 < box.v1 <= f.K.height
    big = object_box(f.K, f.obj2cam, AABB, dilate_px=1000)
    assert (big.u0, big.v0, big.u1, big.v1) == (0, 0, f.K.width, f.K.height)


def test_object_outside_image_or_behind_gives_empty_box():
    f = make_frame(shift_x=5.0)
    assert object_box(f.K, f.obj2cam, AABB).empty
    behind = f.obj2cam.clone()
    behind[0, 3], behind[2, 3] = 0.0, 2.0
    assert object_box(f.K, behind, AABB).empty
    straddle = f.obj2cam.clone()
    straddle[0, 3], straddle[2, 3] = 0.0, 0.0  # camera inside the box: conservative full image
    assert object_box(f.K, straddle, AABB) == PixelBox(0, 0, f.K.width, f.K.height)


def test_full_render_matches_render_image_and_background_outside_box():
    base = Ball()
    f = make_frame()
    out = render_frame(base, f, aabb=AABB, renderer_kwargs=RK)
    assert not out.empty
    ref = render_image(base, f.K, invert_pose(f.obj2cam), RenderSettings(aabb=AABB, background=f.background, **RK))["rgb"]
    torch.testing.assert_close(out.image, ref, atol=1e-5, rtol=0)
    outside = torch.ones(f.K.height, f.K.width, dtype=torch.bool)
    outside[out.box.slices] = False
    assert torch.equal(out.image[outside], f.background[outside])


def test_mask_mode_uses_gt_mask():
    base = Ball()
    f = make_frame()
    f.mask[:, : f.K.width // 2] = 0.0  # half the object hidden by the GT mask
    out = render_frame(base, f, aabb=AABB, renderer_kwargs=RK, mode="mask")
    hidden = f.mask == 0
    torch.testing.assert_close(out.image[hidden], f.background[hidden])
    assert (out.image[f.mask > 0] - f.background[f.mask > 0]).abs().max() > 0.1
    with pytest.raises(ValueError, match="mask"):
        composite_frame({"rgb": out.rgb, "opacity": out.opacity}, f.background, out.box, mode="mask")


def test_empty_frames_return_background_and_flag():
    base = Ball()
    f = make_frame(shift_x=5.0)
    out = render_frame(base, f, aabb=AABB, renderer_kwargs=RK)
    assert out.empty and torch.equal(out.image, f.background)
    g = make_frame()
    g.mask = torch.zeros_like(g.mask)
    out = render_frame(base, g, aabb=AABB, renderer_kwargs=RK, mode="mask")
    assert out.empty and torch.equal(out.image, g.background)
    with pytest.raises(ValueError, match="no mask pixel"):
        render_frame(base, g, aabb=AABB, renderer_kwargs=RK, rays_subset=10)


def test_rays_subset_gradients_only_on_subset_and_matches_full():
    base = Ball().requires_grad_(False)
    pert = PerturbationField(AABB, grid=PerturbationGrid(decoder="linear", base_resolution=4, levels=1))
    field = PerturbedField(base, pert)
    f = make_frame()
    full = render_frame(field, f, aabb=AABB, renderer_kwargs=RK)
    gen = torch.Generator().manual_seed(3)
    sub = render_frame(field, f, aabb=AABB, renderer_kwargs=RK, rays_subset=50, last_full=full.detached(),
                       generator=gen)
    assert sub.subset.shape == (50, 2)
    torch.testing.assert_close(sub.image, full.image.detach(), atol=1e-6, rtol=0)
    assert sub.image.requires_grad
    sub.image.sum().backward()
    assert pert.grids[0].grad.abs().sum() > 0
    # Same seed, same subset.
    again = render_frame(field, f, aabb=AABB, renderer_kwargs=RK, rays_subset=50, last_full=full.detached(),
                         generator=torch.Generator().manual_seed(3))
    assert torch.equal(again.subset, sub.subset)


def test_composite_frame_shape_errors():
    K = Intrinsics(10.0, 10.0, 5.0, 5.0, 10, 10)
    bg = torch.rand(10, 10, 3)
    box = PixelBox(2, 2, 6, 6)
    with pytest.raises(ValueError, match="for the box"):
        composite_frame({"rgb": torch.zeros(3, 3, 3), "opacity": torch.zeros(3, 3)}, bg, box)
    img = composite_frame({"rgb": torch.zeros(4, 4, 3), "opacity": torch.ones(4, 4)}, bg, box)
    assert torch.all(img[2:6, 2:6] == 0) and torch.equal(img[0], bg[0])
    assert K.width == 10
