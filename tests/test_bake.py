"""Tests for bake.py: UV rasterisation, baking an analytic Δ, export round trip, and the pyrender check."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from codesign.bake import bake_check, bake_texture, export_textured_mesh, mesh_texture, texel_surface_points
from codesign.data.procedural import make_can, mesh_aabb
from codesign.fields.perturbation import apply_delta
from codesign.geometry.camera import Intrinsics

H_CAN, R_CAN = 0.102, 0.034


def _delta(x: torch.Tensor) -> torch.Tensor:
    """A smooth analytic colour change: a function of height and of the x coordinate."""
    return torch.stack([8.0 * x[:, 2], -6.0 * x[:, 2], 5.0 * x[:, 0]], dim=-1)


@pytest.fixture(scope="module")
def can():
    return make_can(texture_size=96, segments=32)


def test_rasterised_points_lie_on_the_surface(can):
    rows, cols, pts, nrm = texel_surface_points(can, 96, 96)
    v = 1.0 - (rows + 0.5) / 96
    side = v > 1 / 3 + 1e-6
    # On the side, height is linear in v (make_can's atlas): z = -h/2 + (v - 1/3) * 1.5 h.
    np.testing.assert_allclose(pts[side, 2], -H_CAN / 2 + (v[side] - 1 / 3) * 1.5 * H_CAN, atol=1e-12)
    rho = np.linalg.norm(pts[side, :2], axis=1)
    assert rho.max() <= R_CAN + 1e-12 and rho.min() >= R_CAN * math.cos(math.pi / 32) - 1e-12
    caps = ~side
    assert np.all(np.isclose(np.abs(pts[caps, 2]), H_CAN / 2))
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-9)
    assert len(np.unique(rows * 96 + cols)) == len(rows)


def test_bake_analytic_delta_matches_expectation(can):
    before = np.asarray(mesh_texture(can), dtype=np.float64) / 255.0
    tex = np.asarray(bake_texture(_delta, can, gutter_px=0), dtype=np.float64) / 255.0
    rows, cols, pts, _ = texel_surface_points(can, 96, 96)
    v = 1.0 - (rows + 0.5) / 96
    side = v > 1 / 3 + 1e-6
    # Expected from the analytic surface point (height from v alone, x = r cos(2 pi u) up to the facet chord).
    u = (cols[side] + 0.5) / 96
    z = -H_CAN / 2 + (v[side] - 1 / 3) * 1.5 * H_CAN
    x_exp = torch.tensor(np.stack([R_CAN * np.cos(2 * np.pi * u), np.zeros_like(u), z], -1))
    expect = apply_delta(torch.tensor(before[rows[side], cols[side]]), _delta(x_exp)).numpy()
    # 8-bit rounding (0.5/255) plus the facet chord's x error (5 * r (1 - cos(pi/32)) ~ 1e-3).
    np.testing.assert_allclose(tex[rows[side], cols[side]], expect, atol=0.5 / 255 + 2e-3)
    assert np.abs(tex - before).max() > 0.2  # the change is really there
    # The atlas's unused corner (u > 2/3, v < 1/3) is covered by no triangle: unchanged.
    assert np.array_equal(tex[70:, 70:], before[70:, 70:])


def test_zero_delta_is_bit_identical_and_lowres_bake_is_close(can):
    before = mesh_texture(can)
    same = bake_texture(lambda x: torch.zeros_like(x), can)
    assert np.array_equal(np.asarray(same), np.asarray(before))
    full = np.asarray(bake_texture(_delta, can), dtype=np.float64)
    low = bake_texture(_delta, can, texture_size=48)
    assert low.size == before.size
    # Δ is smooth: a half-resolution bake differs by a few levels at most away from chart borders.
    diff = np.abs(np.asarray(low, dtype=np.float64) - full)[40:60, 10:86]
    assert diff.max() <= 6.0


def test_export_round_trip(tmp_path, can):
    tex = bake_texture(_delta, can)
    obj = export_textured_mesh(can, tex, tmp_path / "out")
    assert obj.exists() and not list((tmp_path / "out").glob("*.tmp"))
    back = trimesh.load(obj, process=False)
    np.testing.assert_allclose(np.asarray(back.visual.uv), np.asarray(can.visual.uv), atol=1e-7)
    np.testing.assert_array_equal(np.asarray(mesh_texture(back)), np.asarray(tex))
    np.testing.assert_allclose(back.vertices, can.vertices, atol=1e-7)


def test_bad_inputs():
    plain = trimesh.creation.box()
    with pytest.raises(ValueError, match="UV texture"):
        bake_texture(_delta, plain)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        bake_texture(lambda x: x[:, :1], make_can(texture_size=64, segments=8))


class _Cylinder(torch.nn.Module):
    """Analytic NeRF of the can's shape, uniform grey, with the analytic Δ applied (the 'perturbed NeRF')."""

    def forward(self, x, d):
        rho = x[:, :2].norm(dim=-1)
        k = 4000.0
        sigma = 2000.0 * torch.sigmoid((R_CAN - rho) * k) * torch.sigmoid((H_CAN / 2 - x[:, 2].abs()) * k)
        return sigma, apply_delta(torch.full_like(x, 0.5), _delta(x))


def test_bake_check_pyrender_matches_perturbed_nerf():
    can = make_can(texture_size=128, segments=48)
    grey = Image.new("RGB", (128, 128), (128, 128, 128))
    material = trimesh.visual.material.SimpleMaterial(image=grey)
    can.visual = trimesh.visual.TextureVisuals(uv=can.visual.uv, image=grey, material=material)
    baked = trimesh.Trimesh(can.vertices, can.faces, process=False,
                            visual=trimesh.visual.TextureVisuals(uv=can.visual.uv, image=grey, material=material))
    tex = bake_texture(_delta, baked)
    baked.visual = trimesh.visual.TextureVisuals(uv=can.visual.uv, image=tex,
                                                 material=trimesh.visual.material.SimpleMaterial(image=tex))
    K = Intrinsics(fx=90.0, fy=90.0, cx=24.0, cy=24.0, width=48, height=48)
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # can axis along the image's vertical
    T[2, 3] = -0.25
    kw = dict(aabb=mesh_aabb(can), renderer_kwargs={"n_samples": 128})
    res = bake_check(baked, _Cylinder(), K, T, **kw)
    assert res["pixels"] > 200 and res["mask_iou"] > 0.9
    assert res["psnr"] >= 28.0, res
    # The check discriminates: the unbaked (grey) mesh does not match the perturbed NeRF.
    assert bake_check(can, _Cylinder(), K, T, **kw)["psnr"] < 25.0


def test_banded_upsampling_matches_interpolate():
    from codesign.bake import _upsampled_bands

    g = torch.rand(37, 53, 3)
    c = torch.rand(37, 53) > 0.5
    ref = torch.nn.functional.interpolate(g.permute(2, 0, 1)[None], size=(150, 200), mode="bilinear",
                                          align_corners=False)[0].permute(1, 2, 0)
    refc = torch.nn.functional.interpolate(c[None, None].float(), size=(150, 200), mode="nearest-exact")[0, 0] > 0
    bands = list(_upsampled_bands(g, c, 200, 150, band=64))
    torch.testing.assert_close(torch.cat([b[2] for b in bands]), ref, atol=1e-5, rtol=0)
    assert torch.equal(torch.cat([b[3] for b in bands]), refc)
