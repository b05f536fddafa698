"""Camera conventions: pixel centres, pixel -> ray -> pixel, distortion against OpenCV, axis converters."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from codesign.geometry.camera import (
    Intrinsics,
    invert_pose,
    opencv_to_opengl,
    opengl_to_opencv,
    pixel_grid,
    pixel_rays,
    project_points,
)
from tests.conftest import TOL

# Realistic lens (k1, k2, k3, p1, p2) in our ordering, and a strongly distorted wide-angle one.
MILD = (-0.1, 0.02, 0.0, 1e-3, -5e-4)
STRONG = (-0.3, 0.1, -0.01, 2e-3, -1e-3)


def _K(dist=(0.0,) * 5) -> Intrinsics:
    return Intrinsics(fx=500.0, fy=480.0, cx=321.3, cy=239.1, width=640, height=480, distortion=dist)


def _pose(seed: int, dtype) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.from_numpy(Rotation.random(random_state=seed).as_matrix())
    T[:3, 3] = torch.tensor([0.4, -1.2, 2.0], dtype=torch.float64)
    return T.to(dtype)


def test_pixel_centres_at_half_integers():
    K = Intrinsics(fx=10.0, fy=10.0, cx=2.0, cy=1.5, width=4, height=3)
    g = pixel_grid(K)
    assert g.shape == (3, 4, 2)
    assert g[0, 0].tolist() == [0.5, 0.5]
    assert g[2, 3].tolist() == [3.5, 2.5]  # (u, v) = (column, row)


def test_axes_convention(dtype):
    """Principal point looks down -z; a pixel to the right goes +x, a pixel lower (larger v) goes -y (OpenGL)."""
    K = _K()
    c2w = torch.eye(4, dtype=dtype)
    px = torch.tensor([[K.cx, K.cy], [K.cx + K.fx, K.cy], [K.cx, K.cy + K.fy]], dtype=dtype)
    _, d = pixel_rays(K, c2w, px, normalize=False)
    torch.testing.assert_close(d, torch.tensor([[0.0, 0, -1], [1, 0, -1], [0, -1, -1]], dtype=dtype))
    o, d = pixel_rays(K.scaled(0.25), c2w)
    assert o.shape == d.shape == (120, 160, 3)
    torch.testing.assert_close(torch.linalg.norm(d, dim=-1), torch.ones(120, 160, dtype=dtype))


@pytest.mark.parametrize("dist", [(0.0,) * 5, MILD, STRONG], ids=["pinhole", "mild", "strong"])
def test_round_trip_pixel_ray_project(dtype, dist):
    K = _K(dist)
    c2w = _pose(0, dtype)
    g = torch.Generator().manual_seed(0)
    px = (torch.rand(500, 2, generator=g, dtype=torch.float64) * torch.tensor([640.0, 480.0], dtype=torch.float64)).to(dtype)
    o, d = pixel_rays(K, c2w, px)
    depth_along = (torch.rand(500, generator=g, dtype=torch.float64) * 5 + 0.5).to(dtype)
    uv, depth = project_points(K, invert_pose(c2w), o + depth_along[:, None] * d)
    tol = 2e-3 if dtype == torch.float32 else 1e-8
    torch.testing.assert_close(uv, px, atol=tol, rtol=0)
    assert (depth > 0).all()


@pytest.mark.parametrize("dist", [MILD, STRONG], ids=["mild", "strong"])
def test_distortion_matches_opencv(dtype, dist):
    """Rays from (distorted) pixels, projected by cv2.projectPoints with the OpenCV-axis pose, land on those pixels."""
    cv2 = pytest.importorskip("cv2")
    K = _K(dist).scaled(0.25)  # same field of view (so the same distortion at the corners), fewer pixels
    c2w = _pose(1, dtype)
    o, d = pixel_rays(K, c2w)  # every pixel, corners included
    pts = (o + 3.0 * d).reshape(-1, 3).double().numpy()
    w2c_cv = invert_pose(opengl_to_opencv(c2w.double())).numpy()
    rvec, _ = cv2.Rodrigues(w2c_cv[:3, :3])
    k1, k2, k3, p1, p2 = dist
    uv, _ = cv2.projectPoints(pts, rvec, w2c_cv[:3, 3], K.matrix(torch.float64).numpy(), np.array([k1, k2, p1, p2, k3]))
    err = np.abs(uv.reshape(120, 160, 2) - pixel_grid(K, torch.float64).numpy()).max()
    assert err < 2.5e-4  # = 1e-3 px at the full 640 x 480 resolution
    # and our forward model equals OpenCV's on arbitrary points (in float32 the stored rotation is orthonormal
    # only to ~1e-7, which cv2.Rodrigues projects away: ~1e-5 px here)
    ours, _ = project_points(K, invert_pose(c2w.double()), torch.from_numpy(pts))
    np.testing.assert_allclose(ours.numpy(), uv.reshape(-1, 2), atol=1e-6 if dtype == torch.float64 else 1e-4)


def test_opengl_opencv_converters(dtype):
    c2w = _pose(2, dtype)
    cv = opengl_to_opencv(c2w)
    torch.testing.assert_close(opencv_to_opengl(cv), c2w)
    # In OpenCV axes the camera looks down +z and y points down.
    torch.testing.assert_close(cv[:3, 2], -c2w[:3, 2])
    torch.testing.assert_close(cv[:3, 1], -c2w[:3, 1])
    # A point projected with the plain OpenCV pinhole (x/z, +z forward) lands on the same pixel as project_points.
    K = _K()
    pts = pixel_rays(K, c2w, torch.tensor([[10.5, 20.5], [600.0, 400.0]], dtype=dtype))
    p = pts[0] + 2.0 * pts[1]
    w2c_cv = invert_pose(cv)
    pc = p @ w2c_cv[:3, :3].T + w2c_cv[:3, 3]
    uv_cv = (pc[:, :2] / pc[:, 2:]) * torch.tensor([K.fx, K.fy], dtype=dtype) + torch.tensor([K.cx, K.cy], dtype=dtype)
    uv, _ = project_points(K, invert_pose(c2w), p)
    atol = 1e-3 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(uv_cv, uv, atol=atol, rtol=0)
    torch.testing.assert_close(uv, torch.tensor([[10.5, 20.5], [600.0, 400.0]], dtype=dtype), atol=atol, rtol=0)


def test_invert_pose(dtype):
    T = _pose(3, dtype)
    atol, rtol = TOL[dtype]
    torch.testing.assert_close(invert_pose(T), torch.linalg.inv(T), atol=10 * atol, rtol=10 * rtol)
    batch = torch.stack([T, _pose(4, dtype)])
    torch.testing.assert_close(invert_pose(batch) @ batch, torch.eye(4, dtype=dtype).expand(2, 4, 4), atol=10 * atol, rtol=0)


def test_scaled_intrinsics_keep_pixel_centres():
    """The centre of a 2x2 block of full-resolution pixels is the centre of the downsampled pixel: same ray."""
    K = _K()
    Ks = K.scaled(0.5)
    assert (Ks.width, Ks.height) == (320, 240)
    c2w = torch.eye(4, dtype=torch.float64)
    _, d_small = pixel_rays(Ks, c2w, torch.tensor([[0.5, 0.5], [100.5, 50.5]], dtype=torch.float64))
    _, d_full = pixel_rays(K, c2w, torch.tensor([[1.0, 1.0], [201.0, 101.0]], dtype=torch.float64))
    torch.testing.assert_close(d_small, d_full)


def test_from_fov():
    K = Intrinsics.from_fov(np.radians(90.0), 200, 100)
    assert K.fx == pytest.approx(100.0) and K.fy == K.fx and (K.cx, K.cy) == (100.0, 50.0)
    assert not K.has_distortion and _K(MILD).has_distortion


def test_pixel_rays_gradcheck_with_distortion():
    K = Intrinsics(fx=20.0, fy=22.0, cx=8.0, cy=6.0, width=16, height=12, distortion=MILD)
    c2w = _pose(5, torch.float64).requires_grad_(True)
    px = torch.tensor([[0.5, 0.5], [15.5, 11.5], [8.0, 6.0]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda T: pixel_rays(K, T, px)[1], (c2w,))
    pts = torch.tensor([[0.1, 0.2, -3.0], [0.5, -0.4, -2.0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p: project_points(K, torch.eye(4, dtype=torch.float64), p)[0], (pts,))
