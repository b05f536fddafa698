"""Silhouette aiming of noisy cameras and the Levenberg-Marquardt pose step against a frozen (analytic) field."""

from __future__ import annotations

import math

import pytest
import torch

from codesign.data.types import ViewDataset
from codesign.geometry.align import pose_errors
from codesign.geometry.camera import Intrinsics, invert_pose, project_points
from codesign.geometry.lie import se3_exp
from codesign.pose.gauss_newton import LMSchedule, ResidualRays, levenberg_marquardt_poses
from codesign.pose.init import aim_at_silhouettes, nearest_point
from codesign.render.renderer import RenderSettings, render_image
from tests.test_pose import AABB, KW, blob, orbit, render_set


def _disc_masks(c2w: torch.Tensor, K: Intrinsics, centre: torch.Tensor, radius_px: float = 3.0) -> torch.Tensor:
    """Masks of a disc of ``radius_px`` around each camera's projection of ``centre`` (a centrally symmetric blob)."""
    uv = _projections(c2w, K, centre)
    vv, uu = torch.meshgrid(torch.arange(K.height) + 0.5, torch.arange(K.width) + 0.5, indexing="ij")
    d2 = (uu[None] - uv[:, 0, None, None]) ** 2 + (vv[None] - uv[:, 1, None, None]) ** 2
    return (d2 <= radius_px**2).to(torch.float32)


def _turned(c2w: torch.Tensor, deg: float, seed: int = 0) -> torch.Tensor:
    """Each camera turned about its own centre (pan / tilt / roll) by ~``deg`` per axis."""
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(c2w.shape[0], 3, generator=g, dtype=c2w.dtype) * math.radians(deg)
    return c2w @ se3_exp(torch.cat([torch.zeros_like(w), w], -1))


def _projections(c2w: torch.Tensor, K: Intrinsics, point: torch.Tensor) -> torch.Tensor:
    """(N, 2) pixel position of ``point`` in each camera."""
    return torch.stack([project_points(K, invert_pose(T), point[None])[0][0] for T in c2w])


def test_aiming_turns_noisy_cameras_back_onto_the_object_and_keeps_their_centres():
    K = Intrinsics.from_fov(math.radians(40), 48, 48)
    true = orbit(6, dtype=torch.float64)
    centre = torch.tensor([0.004, -0.003, 0.002], dtype=torch.float64)
    masks = _disc_masks(true, K, centre)  # the object seen by the true cameras, centred on its projection
    noisy = _turned(true, 6.0, seed=1)
    out = aim_at_silhouettes(noisy, masks, [K] * 6, point=centre)
    # The masks' centroids are the disc centres to within pixel quantisation, so the aim is that good.
    assert torch.equal(out.point, centre)
    # Where each camera sees the centre, against where the true camera does (the disc's centre).
    seen = lambda T: (_projections(T, K, centre) - _projections(true, K, centre)).norm(dim=-1)  # noqa: E731
    assert float(seen(noisy).mean()) > 5.0 and float(seen(out.c2w).max()) < 0.3
    assert torch.equal(out.c2w[:, :3, 3], noisy[:, :3, 3])  # centres untouched
    R = out.c2w[:, :3, :3]
    assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3, dtype=R.dtype).expand_as(R), atol=1e-12)
    assert out.turn_deg.shape == (6,) and float(out.turn_deg.min()) > 0.5


def test_aiming_leaves_already_aimed_cameras_alone_and_finds_their_common_point():
    K = Intrinsics.from_fov(math.radians(40), 32, 32)
    true = orbit(5, dtype=torch.float64)
    centre = torch.tensor([0.003, 0.0, -0.002], dtype=torch.float64)
    masks = _disc_masks(true, K, centre, radius_px=4.5)
    out = aim_at_silhouettes(true, masks, [K] * 5)  # the point from the rays' least squares
    assert float((out.point - centre).norm()) < 1e-3
    assert float(out.turn_deg.max()) < 0.3 and float(out.miss.max()) < 5e-3


def test_aiming_at_the_rays_own_point_is_biased_by_their_noise():
    """Without the known centre the cameras are aimed at the noisy rays' least-squares point: documented."""
    K = Intrinsics.from_fov(math.radians(40), 48, 48)
    true = orbit(6, dtype=torch.float64)
    masks = _disc_masks(true, K, torch.zeros(3, dtype=torch.float64))
    noisy = _turned(true, 6.0, seed=1)
    own = aim_at_silhouettes(noisy, masks, [K] * 6)
    assert float(own.point.norm()) > 3e-3  # ~ 0.16 m x 6 deg / sqrt(6)
    hit = (_projections(own.c2w, K, own.point) - _projections(true, K, torch.zeros(3, dtype=torch.float64)))
    assert float(hit.norm(dim=-1).max()) < 0.3  # each camera sees that point where the true one sees the object


def test_aiming_bad_input():
    K = Intrinsics.from_fov(math.radians(40), 16, 16)
    c2w = orbit(3)
    masks = torch.ones(3, 16, 16)
    masks[1] = 0
    with pytest.raises(ValueError, match="mask of view 1 is empty"):
        aim_at_silhouettes(c2w, masks, [K] * 3)
    with pytest.raises(ValueError, match="N >= 2"):
        aim_at_silhouettes(c2w[:1], masks[:1], [K])
    with pytest.raises(ValueError, match="masks"):
        aim_at_silhouettes(c2w, masks[:2], [K] * 3)
    o = torch.zeros(3, 3, dtype=torch.float64)
    o[:, 0] = torch.tensor([0.0, 1.0, 2.0])
    d = torch.tensor([[0.0, 0.0, 1.0]] * 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="parallel"):
        nearest_point(o, d)


def _views(n: int, res: int) -> tuple[ViewDataset, Intrinsics]:
    K = Intrinsics.from_fov(math.radians(40), res, res)
    c2w = orbit(n)
    images, masks = render_set(c2w, K)
    return ViewDataset(images=images, intrinsics=[K] * n, c2w=c2w, masks=masks, aabb=AABB), K


def test_levenberg_marquardt_recovers_perturbed_cameras_of_an_exact_field():
    views, _ = _views(3, 24)
    g = torch.Generator().manual_seed(4)
    xi = torch.cat([torch.randn(3, 3, generator=g) * 0.003, torch.randn(3, 3, generator=g) * 0.03], -1)
    start = views.c2w @ se3_exp(xi)
    out = levenberg_marquardt_poses(blob, views, start, pivot=torch.zeros(3), translation_scale=0.16, render_kw=KW,
                                    schedule=LMSchedule(iterations=8), rays=ResidualRays(per_view=None))
    rot0, tr0 = pose_errors(start, views.c2w)
    rot1, tr1 = pose_errors(out.c2w, views.c2w)
    assert float(rot0.min()) > 1.0  # ~2 deg off to start with
    assert float(rot1.max()) < 0.1 and float(tr1.max()) < 2e-4
    assert out.losses[-1] < 0.05 * out.losses[0]
    assert all(b <= a + 1e-12 for a, b in zip(out.losses, out.losses[1:]))  # only improving steps are taken
    assert out.damping.shape == (3,)


def test_levenberg_marquardt_at_the_true_poses_does_not_drift():
    views, _ = _views(2, 16)
    out = levenberg_marquardt_poses(blob, views, views.c2w, pivot=torch.zeros(3), translation_scale=0.16,
                                    render_kw=KW, schedule=LMSchedule(iterations=3), rays=ResidualRays(per_view=None))
    rot, trans = pose_errors(out.c2w, views.c2w)
    assert float(rot.max()) < 0.05 and float(trans.max()) < 1e-4
    assert out.losses[0] < 1e-10


def test_levenberg_marquardt_bad_input():
    views, _ = _views(2, 8)
    with pytest.raises(ValueError, match=r"c2w must be \(2, 4, 4\)"):
        levenberg_marquardt_poses(blob, views, views.c2w[:1], pivot=torch.zeros(3), translation_scale=1.0, render_kw=KW)
    with pytest.raises(ValueError, match="damping > 0"):
        levenberg_marquardt_poses(blob, views, views.c2w, pivot=torch.zeros(3), translation_scale=1.0, render_kw=KW,
                                  schedule=LMSchedule(damping=0.0))


def test_search_spin_orbits_cameras_back_by_angles_beyond_lm_reach_and_leaves_good_ones():
    from codesign.pose.spin import SpinGrid, search_spin, turn_about_axis

    K = Intrinsics.from_fov(math.radians(40), 24, 24)
    c2w = orbit(3)
    images, masks = render_set(c2w, K)
    views = ViewDataset(images=images, intrinsics=[K] * 3, c2w=c2w, masks=masks, aabb=AABB)
    turns = torch.tensor([12.0, -8.0, 0.0])
    start = turn_about_axis(c2w, torch.deg2rad(turns), torch.tensor([0.0, 0.0, 1.0]), torch.zeros(3))
    assert float(pose_errors(start, c2w)[0][0]) > 11.0  # the first camera is 12 deg off
    out = search_spin(blob, views, start, pivot=torch.zeros(3), render_kw=KW,
                      grid=SpinGrid(span_deg=20.0, step_deg=1.0), rays=ResidualRays(per_view=None))
    assert out.offsets_deg.numel() == 41 and out.losses.shape == (3, 41)
    assert torch.allclose(out.turn_deg, -turns.double(), atol=1.0)  # to the grid step
    assert float(pose_errors(out.c2w, c2w)[0].max()) <= 1.0
    assert float(out.turn_deg[2]) == 0.0 and torch.equal(out.c2w[2], start[2])  # already right: left alone
    # A gain threshold nothing reaches leaves every camera where it was.
    same = search_spin(blob, views, start, pivot=torch.zeros(3), render_kw=KW,
                       grid=SpinGrid(span_deg=4.0, step_deg=2.0, min_gain=0.99), rays=ResidualRays(per_view=64))
    assert torch.equal(same.c2w, start) and not same.turn_deg.any()
    with pytest.raises(ValueError, match="span_deg > 0"):
        search_spin(blob, views, start, pivot=torch.zeros(3), render_kw=KW, grid=SpinGrid(step_deg=0.0))
    with pytest.raises(ValueError, match=r"c2w must be \(3, 4, 4\)"):
        search_spin(blob, views, start[:1], pivot=torch.zeros(3), render_kw=KW)


def _with_noise(views: ViewDataset, sigma: float, seed: int) -> ViewDataset:
    """The views with N(0, sigma^2) added to every pixel channel (the noise the Cramer-Rao bound assumes)."""
    g = torch.Generator().manual_seed(seed)
    out = views.subset(list(range(len(views))))
    out.images = views.images + sigma * torch.randn(views.images.shape, generator=g)
    return out


def _ringed(x, d):
    """An ellipsoid symmetric about z, coloured by height only: a camera's spin about z is not in its image."""
    r = ((x[:, 0] ** 2 + x[:, 1] ** 2) / 0.04**2 + x[:, 2] ** 2 / 0.05**2).sqrt()
    sigma = 300.0 * torch.sigmoid((1.0 - r) / 0.05)
    rgb = 0.5 + 0.4 * torch.sin(150.0 * x[:, 2:3] + torch.tensor([0.0, 2.0, 4.0], dtype=x.dtype))
    return sigma, rgb


def test_pose_information_predicts_the_scatter_of_lm_poses_on_noisy_images():
    """The Cramer-Rao covariance matches how far LM's poses scatter over noise draws (colour residuals only)."""
    from codesign.pose.gauss_newton import pose_information

    views, _ = _views(2, 16)
    sigma = 0.02
    kw = dict(pivot=torch.zeros(3), translation_scale=0.16, render_kw=KW,
              rays=ResidualRays(per_view=None, mask_weight=0.0))
    info = pose_information(blob, _with_noise(views, sigma, 0), views.c2w, **kw)
    assert info.covariance.shape == (2, 6, 6) and info.rays.tolist() == [256, 256]
    assert torch.allclose(info.noise, torch.full((2,), sigma**2, dtype=torch.float64), rtol=0.2)
    predicted = torch.diagonal(info.covariance[:, 3:, 3:], dim1=1, dim2=2).sum(-1)  # E[angle^2] (rad^2)
    sq = []
    for s in range(1, 9):
        out = levenberg_marquardt_poses(blob, _with_noise(views, sigma, s), views.c2w,
                                        schedule=LMSchedule(iterations=4), **kw)
        sq.append(torch.deg2rad(pose_errors(out.c2w.double(), views.c2w.double())[0]) ** 2)
    measured = torch.stack(sq).mean(0)  # (2,) per camera over 8 draws
    ratio = (measured / predicted).sqrt()
    assert float(ratio.min()) > 0.6 and float(ratio.max()) < 1.6, ratio
    assert float(info.rotation_std_deg().max()) < 0.5


def test_pose_information_flags_the_spin_a_symmetric_object_does_not_pin():
    from codesign.pose.gauss_newton import pose_information

    K = Intrinsics.from_fov(math.radians(40), 16, 16)
    c2w = orbit(2)
    images = torch.stack([render_image(_ringed, K, c, RenderSettings(**KW))["rgb"] for c in c2w])
    views = ViewDataset(images=images, intrinsics=[K] * 2, c2w=c2w, aabb=AABB)
    kw = dict(pivot=torch.zeros(3), translation_scale=0.16, render_kw=KW, rays=ResidualRays(per_view=None))
    sym = pose_information(_ringed, _with_noise(views, 0.02, 0), c2w, **kw)
    tex_views, _ = _views(2, 16)
    tex = pose_information(blob, _with_noise(tex_views, 0.02, 0), tex_views.c2w, **kw)
    assert float(sym.rotation_std_deg().min()) > 100 * float(tex.rotation_std_deg().max())
    axis = sym.weakest_rotation_axis(c2w)
    assert float(axis[:, 2].abs().min()) > 0.99  # about the object's axis
    with pytest.raises(ValueError, match=r"c2w must be \(2, 4, 4\)"):
        pose_information(blob, views, c2w[:1], **kw)


def test_spin_margin_tells_a_pinned_spin_from_a_symmetric_one():
    """The margin is large where the print pins the spin and ~0 where another turn explains the image as well
    (images with pixel noise, so the best loss is the noise floor, as in real views)."""
    from codesign.pose.spin import SpinGrid, search_spin

    K = Intrinsics.from_fov(math.radians(40), 16, 16)
    c2w = orbit(2)
    images = torch.stack([render_image(_ringed, K, c, RenderSettings(**KW))["rgb"] for c in c2w])
    ringed = ViewDataset(images=images, intrinsics=[K] * 2, c2w=c2w, aabb=AABB)
    textured, _ = _views(2, 16)
    kw = dict(pivot=torch.zeros(3), render_kw=KW, grid=SpinGrid(span_deg=12.0, step_deg=2.0),
              rays=ResidualRays(per_view=None))
    sym = search_spin(_ringed, _with_noise(ringed, 0.02, 0), c2w, **kw)
    tex = search_spin(blob, _with_noise(textured, 0.02, 1), textured.c2w, **kw)
    assert float(sym.margin().max()) < 0.01, sym.margin()
    assert float(tex.margin().min()) > 0.5, tex.margin()
    assert torch.equal(tex.offsets_deg[tex.losses.argmin(-1)], torch.zeros(2, dtype=tex.offsets_deg.dtype))  # at the truth
    with pytest.raises(ValueError, match="window_deg must be > 0"):
        tex.margin(window_deg=12.0)  # no candidate outside the window
