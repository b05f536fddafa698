"""Held-out evaluation, orbit GIF and the super-resolution protocol on the analytic ball scene."""

from __future__ import annotations

import pytest
import torch
from PIL import Image

from codesign.evaluation import (
    downsample_views,
    evaluate_views,
    lpips_available,
    orbit_poses,
    psnr,
    super_resolution_study,
    write_orbit_gif,
)
from tests._toy_scene import AABB, VoxelField, ball_colour, ball_field, sphere_dataset

KW = dict(near=0.0, far=10.0, aabb=AABB, n_samples=32, n_importance=16)


@pytest.fixture(autouse=True)
def _one_thread():
    # The CI machine is shared: one intra-op thread avoids oversubscription; restored afterwards.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def views():
    return sphere_dataset(n_views=6, res=32)


def test_exact_field_scores_high_and_a_wrong_one_low(views):
    good = evaluate_views(ball_field(), views, **KW)
    assert len(good["per_view"]) == 6
    # Only the silhouette's anti-aliasing differs from the exact render: > 30 dB on the object.
    assert good["mean"]["psnr_object"] > 30.0 and good["mean"]["ssim"] > 0.95

    def wrong(x, d):
        s, _ = ball_field()(x, d)
        return s, 1.0 - ball_colour(x)

    bad = evaluate_views(wrong, views, **KW)
    assert bad["mean"]["psnr_object"] < good["mean"]["psnr_object"] - 15
    # The object PSNR only counts (dilated) object pixels, so it is lower than the full-image one here.
    assert bad["mean"]["psnr_object"] < bad["mean"]["psnr_full"]
    untrained = evaluate_views(VoxelField(res=8), views, **KW)
    assert untrained["mean"]["psnr_object"] < 12.0


def test_lpips_is_reported_or_explained(views):
    ok, msg = lpips_available()
    res = evaluate_views(ball_field(), views.subset([0]), **KW)
    if ok:
        assert res["per_view"][0]["lpips"] is not None
    else:
        assert res["per_view"][0]["lpips"] is None and res["mean"]["lpips"] is None
        assert "LPIPS not computed" in res["lpips_message"] == msg


def test_psnr_mask_and_errors():
    a, b = torch.zeros(4, 4, 3), torch.zeros(4, 4, 3)
    b[0, 0] = 1.0
    m = torch.zeros(4, 4)
    m[2:, 2:] = 1
    assert psnr(a, b, m) == 100.0  # error outside the mask is ignored (floored MSE)
    assert psnr(a, b) == pytest.approx(-10 * torch.log10(torch.tensor(3 / 48)).item(), rel=1e-6)
    with pytest.raises(ValueError, match="shape"):
        psnr(a, torch.zeros(2, 2, 3))


def test_orbit_gif(tmp_path, views):
    poses = orbit_poses([0, 0, 0], radius=2.0, n_frames=4, elevation_deg=30)
    assert poses.shape == (4, 4, 4)
    torch.testing.assert_close(poses[:, :3, 3].norm(dim=-1), torch.full((4,), 2.0))
    # Each camera looks at the centre: -z axis points from the eye to the origin.
    torch.testing.assert_close(-poses[:, :3, 2], -poses[:, :3, 3] / 2.0)
    K = views.intrinsics[0].scaled(0.5)
    path = write_orbit_gif(ball_field(), K, poses, tmp_path / "orbit.gif", background=torch.ones(3), **KW)
    with Image.open(path) as im:
        assert im.n_frames == 4 and im.size == (16, 16)


def test_super_resolution_protocol(views):
    lr = downsample_views(views, 4)
    assert lr.images.shape == (6, 8, 8, 3) and lr.intrinsics[0].width == 8
    res = super_resolution_study(ball_field(), views, factor=4, **KW)
    assert set(res.mean) == {"field", "nearest", "bilinear", "bicubic"}
    assert len(res.per_image["field"]["psnr"]) == 6
    # The exact field is resolution-free, so it beats every upsampling on every image: the two-sided exact
    # Wilcoxon p-value with 6 pairs all of one sign is 2 / 2**6.
    for m in ("nearest", "bilinear", "bicubic"):
        assert all(f > b for f, b in zip(res.per_image["field"]["psnr"], res.per_image[m]["psnr"]))
        assert res.p_values[m]["psnr"] == pytest.approx(2 / 64)
    assert "| bicubic |" in res.table and "p PSNR" in res.table
    with pytest.raises(ValueError, match="factor"):
        downsample_views(views, 5)
