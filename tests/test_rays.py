"""Ray-box slab test and NeRF's NDC ray mapping."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from codesign.geometry.camera import Intrinsics, pixel_rays
from codesign.geometry.rays import ndc_rays, ray_aabb
from tests.conftest import TOL

BOX = [[-1.0, -2.0, -0.5], [1.0, 0.5, 1.5]]


def _box(dtype):
    return torch.tensor(BOX, dtype=dtype)


def test_axis_ray_values(dtype):
    o = torch.tensor([[0.0, 0.0, 5.0], [0.0, 0.0, -5.0]], dtype=dtype)
    d = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 2.0]], dtype=dtype)
    t0, t1, hit = ray_aabb(o, d, _box(dtype))
    assert hit.tolist() == [True, True]
    torch.testing.assert_close(t0, torch.tensor([3.5, 2.25], dtype=dtype))
    torch.testing.assert_close(t1, torch.tensor([5.5, 3.25], dtype=dtype))
    assert t0.dtype == dtype


def test_random_rays_against_dense_sampling(dtype):
    """Hits: o + t d at t_near/t_far lies on the box surface, the midpoint inside; misses: no sample is inside."""
    g = torch.Generator().manual_seed(1)
    n = 400
    o = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * 8.0
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    box = _box(torch.float64)
    t0, t1, hit = ray_aabb(o.to(dtype), d.to(dtype), box.to(dtype))
    t0, t1 = t0.double(), t1.double()
    assert hit.any() and (~hit).any()
    atol = 1e-4 if dtype == torch.float32 else 1e-9
    lo, hi = box[0], box[1]
    inside = lambda p, tol: ((p >= lo - tol) & (p <= hi + tol)).all(-1)  # noqa: E731
    for t in (t0[hit], t1[hit]):
        p = o[hit] + t[:, None] * d[hit]
        assert inside(p, atol).all()
        # on the surface unless the origin is inside (t_near = 0)
        on_face = ((p - lo).abs() < atol) | ((p - hi).abs() < atol)
        assert (on_face.any(-1) | (t == 0)).all()
    mid = o[hit] + (0.5 * (t0[hit] + t1[hit]))[:, None] * d[hit]
    assert inside(mid, atol).all()
    ts = torch.linspace(0.0, 20.0, 4001, dtype=torch.float64)
    samples = o[~hit, None, :] + ts[None, :, None] * d[~hit, None, :]
    assert not inside(samples, -1e-9).any()
    assert (t0[~hit] == 0).all() and (t1[~hit] == 0).all()


def test_origin_inside_box_clamps_t_near(dtype):
    o = torch.tensor([[0.2, -0.1, 0.3]], dtype=dtype)
    d = torch.tensor([[1.0, 0.0, 0.0]], dtype=dtype)
    t0, t1, hit = ray_aabb(o, d, _box(dtype))
    assert hit.item() and t0.item() == 0.0
    torch.testing.assert_close(t1, torch.tensor([0.8], dtype=dtype))


def test_box_behind_origin_misses(dtype):
    o = torch.tensor([[0.0, 0.0, 5.0]], dtype=dtype)
    d = torch.tensor([[0.0, 0.0, 1.0]], dtype=dtype)
    _, _, hit = ray_aabb(o, d, _box(dtype))
    assert not hit.item()


def test_zero_direction_components_no_nan(dtype):
    box = _box(dtype)
    # Parallel to the x and y slabs: inside both (hit), outside x (miss), exactly on the x = 1 plane (hit).
    o = torch.tensor([[0.0, 0.0, 4.0], [3.0, 0.0, 4.0], [1.0, 0.0, 4.0], [-0.0, -0.0, 4.0]], dtype=dtype)
    d = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [-0.0, 0.0, -1.0]], dtype=dtype)
    o.requires_grad_(True)
    d.requires_grad_(True)
    t0, t1, hit = ray_aabb(o, d, box)
    assert hit.tolist() == [True, False, True, True]
    torch.testing.assert_close(t0[hit], torch.tensor([2.5, 2.5, 2.5], dtype=dtype))
    torch.testing.assert_close(t1[hit], torch.tensor([4.5, 4.5, 4.5], dtype=dtype))
    (t0.sum() + t1.sum()).backward()
    assert torch.isfinite(o.grad).all() and torch.isfinite(d.grad).all()
    # gradient of t_near w.r.t. the origin's z: t = (hi_z - o_z) / d_z -> d t / d o_z = 1 for d_z = -1
    assert o.grad[0, 2].item() == pytest.approx(2.0)


def test_zero_direction_vector_is_a_miss(dtype):
    o = torch.tensor([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0]], dtype=dtype)
    d = torch.zeros(2, 3, dtype=dtype)
    t0, t1, hit = ray_aabb(o, d, _box(dtype))
    assert not hit.any()
    assert torch.isfinite(t0).all() and torch.isfinite(t1).all()


def test_grazing_edge_and_corner_hit(dtype):
    o = torch.tensor([[1.0, 0.5, 5.0], [2.0, 0.0, 1.5]], dtype=dtype)
    d = torch.tensor([[0.0, 0.0, -1.0], [-1.0, 0.5, 0.0]], dtype=dtype)  # along an edge; touches the corner (1, .5, 1.5)
    t0, t1, hit = ray_aabb(o, d, _box(dtype))
    assert hit.tolist() == [True, True]
    assert t0[1].item() == pytest.approx(1.0) and t1[1].item() == pytest.approx(1.0)


def test_broadcast_and_shape_errors():
    o = torch.zeros(4, 5, 3)
    d = torch.tensor([0.0, 0.0, -1.0])
    t0, t1, hit = ray_aabb(o + torch.tensor([0.0, 0.0, 3.0]), d, torch.tensor(BOX))
    assert t0.shape == (4, 5) and hit.all()
    with pytest.raises(ValueError, match="aabb"):
        ray_aabb(o, d.expand(4, 5, 3), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="origins"):
        ray_aabb(torch.zeros(4, 2), torch.zeros(4, 2), torch.tensor(BOX))


# ------------------------------------------------------------------------------------------------------------ NDC


def _nerf_ndc_reference(H, W, focal, near, rays_o, rays_d):
    """NeRF paper, appendix C, written out in numpy (centred principal point)."""
    t = -(near + rays_o[..., 2]) / rays_d[..., 2]
    rays_o = rays_o + t[..., None] * rays_d
    o0 = -1.0 / (W / (2.0 * focal)) * rays_o[..., 0] / rays_o[..., 2]
    o1 = -1.0 / (H / (2.0 * focal)) * rays_o[..., 1] / rays_o[..., 2]
    o2 = 1.0 + 2.0 * near / rays_o[..., 2]
    d0 = -1.0 / (W / (2.0 * focal)) * (rays_d[..., 0] / rays_d[..., 2] - rays_o[..., 0] / rays_o[..., 2])
    d1 = -1.0 / (H / (2.0 * focal)) * (rays_d[..., 1] / rays_d[..., 2] - rays_o[..., 1] / rays_o[..., 2])
    d2 = -2.0 * near / rays_o[..., 2]
    return np.stack([o0, o1, o2], -1), np.stack([d0, d1, d2], -1)


def _pose(dtype):
    c2w = torch.eye(4, dtype=dtype)
    c2w[:3, 3] = torch.tensor([0.1, -0.2, 0.3], dtype=dtype)
    return c2w


def test_ndc_matches_paper_formula(dtype):
    K = Intrinsics(fx=30.0, fy=30.0, cx=16.0, cy=12.0, width=32, height=24)
    o, d = pixel_rays(K, _pose(dtype))
    o_n, d_n = ndc_rays(K, o, d, near=1.0)
    ref_o, ref_d = _nerf_ndc_reference(24, 32, 30.0, 1.0, o.double().numpy(), d.double().numpy())
    atol, rtol = TOL[dtype]
    np.testing.assert_allclose(o_n.double().numpy(), ref_o, atol=10 * atol, rtol=10 * rtol)
    np.testing.assert_allclose(d_n.double().numpy(), ref_d, atol=10 * atol, rtol=10 * rtol)
    assert o_n.dtype == dtype


def test_ndc_geometry_off_centre(dtype):
    """NDC x, y of a ray's origin are its pixel's position in [-1, 1]; points along the ray map onto o' + t' d'."""
    K = Intrinsics(fx=40.0, fy=36.0, cx=14.0, cy=13.0, width=32, height=24)
    # The NDC frame is the world frame seen as a camera at the origin: use a camera there.
    o, d = pixel_rays(K, torch.eye(4, dtype=torch.float64), normalize=False)
    o_n, d_n = ndc_rays(K, o.to(dtype), d.to(dtype), near=0.5)
    uv = torch.stack(torch.meshgrid(torch.arange(24.0) + 0.5, torch.arange(32.0) + 0.5, indexing="ij")[::-1], -1)
    # o' is the point where the ray crosses z = -0.5 (the near plane) -> NDC z = -1 there.
    torch.testing.assert_close(o_n[..., 0].double(), 2.0 * uv[..., 0].double() / 32 - 1.0, atol=1e-5, rtol=0)
    torch.testing.assert_close(o_n[..., 1].double(), 1.0 - 2.0 * uv[..., 1].double() / 24, atol=1e-5, rtol=0)
    torch.testing.assert_close(o_n[..., 2].double(), torch.full((24, 32), -1.0, dtype=torch.float64), atol=1e-5, rtol=0)
    # A world point further along the ray: its NDC image (x', y', z') lies on the NDC ray with t' in (0, 1).
    t_near = -(0.5 + o[..., 2]) / d[..., 2]
    p = o + (t_near + 3.0)[..., None] * d
    x, y, z = p.unbind(-1)
    p_ndc = torch.stack([-2 * 40.0 / 32 * x / z + (2 * 14.0 / 32 - 1), -2 * 36.0 / 24 * y / z + (1 - 2 * 13.0 / 24), 1 + 2 * 0.5 / z], -1)
    tp = (p_ndc[..., 2] - o_n[..., 2].double()) / d_n[..., 2].double()
    assert ((tp > 0) & (tp < 1)).all()
    torch.testing.assert_close(o_n.double() + tp[..., None] * d_n.double(), p_ndc, atol=1e-4, rtol=0)


def test_ndc_rejects_bad_near():
    K = Intrinsics(fx=1.0, fy=1.0, cx=1.0, cy=1.0, width=2, height=2)
    with pytest.raises(ValueError, match="near"):
        ndc_rays(K, torch.zeros(1, 3), torch.tensor([[0.0, 0.0, -1.0]]), near=0.0)
