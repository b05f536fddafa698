"""render_rays / render_image / occupancy grid on the analytic ball scene."""

from __future__ import annotations

import pytest
import torch

from codesign.geometry.camera import Intrinsics
from codesign.render import OccupancyGrid, RenderSettings, render_image, render_rays
from tests._toy_scene import AABB, RADIUS, VoxelField, ball_field, sphere_dataset

KW = dict(near=0.0, far=10.0, aabb=AABB, n_samples=64)


@pytest.fixture(autouse=True)
def _one_thread():
    # The CI machine is shared: one intra-op thread avoids oversubscription; restored afterwards.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def scene():
    return sphere_dataset(n_views=2, res=24)


@pytest.fixture(scope="module")
def ball_grid():
    grid = OccupancyGrid(AABB, resolution=32)
    grid.update(lambda x: ball_field()(x, x)[0])
    return grid


def _iou(a, b):
    a, b = a > 0.5, b > 0.5
    return float((a & b).sum()) / float((a | b).sum())


def test_image_of_the_ball_matches_the_analytic_render(scene):
    K, c2w = scene.intrinsics[0], scene.c2w[0]
    bg = torch.tensor(scene.background)
    out = render_image(ball_field(), K, c2w, RenderSettings(background=bg, n_importance=32, **KW))
    assert out["rgb"].shape == (24, 24, 3) and out["opacity"].shape == (24, 24)
    assert _iou(out["opacity"], scene.masks[0]) > 0.95
    hit = (scene.masks[0] > 0.5) & (out["opacity"] > 0.99)
    # Fine samples put the surface within a fraction of a coarse bin (1.2 m / 64 ≈ 0.02 m).
    assert (out["zdepth"][hit] - scene.depths[0][hit]).abs().median() < 0.01
    err = (out["rgb"] - scene.images[0]).abs()
    assert err[hit].mean() < 0.02


def test_occupancy_grid_marks_the_ball_and_decays(ball_grid):
    q = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.45], [0.58, 0.58, 0.58], [2.0, 0.0, 0.0]])
    assert ball_grid.query(q).tolist() == [True, True, False, False]
    frac = ball_grid.occupied_fraction
    ball_vol = 4 / 3 * torch.pi * RADIUS**3 / 1.2**3
    assert ball_vol < frac < 2 * ball_vol  # the ball plus a one-cell dilation shell
    grid = OccupancyGrid(AABB, resolution=8, decay=0.5)
    assert grid.query(q[:1]).all()  # before any update everything counts as occupied
    grid.update(lambda x: torch.full(x.shape[:1], 1e3))
    for _ in range(30):
        grid.update(lambda x: torch.zeros(x.shape[:1]))
    assert grid.occupied_fraction == 0.0


def test_occupancy_and_early_stop_skip_work_without_changing_the_image(scene, ball_grid):
    K, c2w = scene.intrinsics[1], scene.c2w[1]
    bg = torch.tensor(scene.background)
    full = render_image(ball_field(), K, c2w, RenderSettings(background=bg, early_stop_eps=0.0, **KW))
    fast = render_image(ball_field(), K, c2w, RenderSettings(background=bg, occupancy=ball_grid, early_stop_eps=1e-4, **KW))
    assert (full["rgb"] - fast["rgb"]).abs().max() < 1e-3
    assert int(fast["n_evals"]) < 0.5 * int(full["n_evals"])


def test_chunks_boxes_and_pixel_subsets_agree(scene):
    K, c2w = scene.intrinsics[0], scene.c2w[0]
    bg_img = torch.rand(24, 24, 3)
    full = render_image(ball_field(), K, c2w, RenderSettings(background=bg_img, **KW), chunk=10_000)
    small = render_image(ball_field(), K, c2w, RenderSettings(background=bg_img, **KW), chunk=37)
    torch.testing.assert_close(full["rgb"], small["rgb"])
    box = render_image(ball_field(), K, c2w, RenderSettings(background=bg_img, **KW), box=(3, 5, 20, 11))
    assert box["rgb"].shape == (6, 17, 3)
    torch.testing.assert_close(box["rgb"], full["rgb"][5:11, 3:20])
    pix = torch.tensor([[0, 0], [12, 12], [23, 7]])
    sub = render_image(ball_field(), K, c2w, RenderSettings(background=bg_img, **KW), pixels=pix)
    torch.testing.assert_close(sub["rgb"], full["rgb"][pix[:, 1], pix[:, 0]])
    # Where the ray sees no matter the per-pixel background photo shows through unchanged.
    empty = full["opacity"] == 0
    assert empty.any() and torch.equal(full["rgb"][empty], bg_img[empty])
    with pytest.raises(ValueError, match="box"):
        render_image(ball_field(), K, c2w, RenderSettings(**KW), box=(30, 30, 40, 40))
    with pytest.raises(ValueError, match="background"):
        render_image(ball_field(), K, c2w, RenderSettings(background=torch.rand(5, 5, 3), **KW))


def test_gradients_reach_the_field_and_the_rays():
    field = VoxelField(res=8)
    with torch.no_grad():
        field.raw.normal_()
    o = torch.tensor([[0.0, 0.0, 2.0], [0.1, 0.0, 2.0]], requires_grad=True)
    d = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    out = render_rays(o, d, field, RenderSettings(near=0.0, far=10.0, aabb=AABB, n_samples=32, n_importance=16,
                                                  background=torch.ones(3)), return_samples=True)
    (out["rgb"].sum() + out["rgb_coarse"].sum() + out["depth"].sum()).backward()
    assert field.raw.grad.abs().sum() > 0 and torch.isfinite(field.raw.grad).all()
    assert o.grad.abs().sum() > 0 and torch.isfinite(o.grad).all()
    assert out["t"].shape == (2, 49) and out["weights"].shape == (2, 48)


def test_missed_rays_and_camera_inside_the_box():
    o = torch.tensor([[3.0, 3.0, 3.0], [0.0, 0.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    out = render_rays(o, d, ball_field(), RenderSettings(background=torch.tensor([0.0, 1.0, 0.0]), **KW))
    assert not bool(out["hit"][0]) and bool(out["hit"][1])
    assert torch.equal(out["rgb"][0], torch.tensor([0.0, 1.0, 0.0]))
    # From the centre the ray starts inside the (opaque) ball: it is opaque at once, colour of +x direction.
    assert float(out["opacity"][1]) > 0.999
    assert float(out["depth"][1]) < 0.01


def test_ndc_forward_facing_plane():
    # A plane at world z = -3 in front of a camera at the origin: NDC z = 1 + 2 near / z = 1/3 beyond it.
    K = Intrinsics(fx=20.0, fy=20.0, cx=8.0, cy=8.0, width=16, height=16)

    def plane(x, d):
        return 1e4 * (x[:, 2] > 1.0 / 3.0).to(x), torch.tensor([1.0, 0.0, 0.0]).expand(x.shape[0], 3)

    out = render_image(plane, K, torch.eye(4), RenderSettings(near=1.0, far=1.0, n_samples=128, ndc=True,
                                                              background=torch.zeros(3), early_stop_eps=0.0))
    assert (out["opacity"] > 0.99).all()
    torch.testing.assert_close(out["rgb"], torch.tensor([1.0, 0.0, 0.0]).expand(16, 16, 3), atol=1e-3, rtol=0)
    # NDC t of the plane: (z_ndc + 1) / 2 along the central ray, up to half a bin.
    centre = out["depth"][8, 8]
    assert abs(float(centre) - (1 / 3 + 1) / 2) < 1.0 / 128


def _split_pair():
    """A tiny GridField (has feature/rgb, so render_rays takes the two-pass path) and its plain-callable view."""
    from codesign.fields import GridField, GridMLPSpec, GridSpec

    torch.manual_seed(0)
    f = GridField(aabb=AABB, grid=GridSpec(n_levels=2, base_res=4, finest_res=8, backend="torch"),
                  mlp=GridMLPSpec(hidden=16))
    with torch.no_grad():
        f.encoding.table.normal_(0.0, 1.0)
    return f, (lambda x, d: f(x, d))


def test_two_pass_colour_matches_the_single_call_and_its_error_is_bounded():
    field, plain = _split_pair()
    g = torch.Generator().manual_seed(1)
    o = torch.randn(64, 3, generator=g) * 0.2 + torch.tensor([0.0, 0.0, 3.0])
    d = torch.nn.functional.normalize(torch.randn(64, 3, generator=g) * 0.1 + torch.tensor([0.0, 0.0, -1.0]), dim=-1)
    kw = dict(KW, early_stop_eps=0.0)
    ref = render_rays(o, d, plain, RenderSettings(**kw), return_samples=True)
    assert int(ref["n_evals_colour"]) == int(ref["n_evals"])
    # Threshold 0: every sample gets its colour, the result and the gradients equal the single call's.
    exact = render_rays(o, d, field, RenderSettings(**kw, colour_eps=0.0))
    torch.testing.assert_close(exact["rgb"], ref["rgb"], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(exact["opacity"], ref["opacity"], atol=1e-6, rtol=1e-5)
    ga = torch.autograd.grad(exact["rgb"].sum(), field.encoding.table)[0]
    gb = torch.autograd.grad(render_rays(o, d, plain, RenderSettings(**kw))["rgb"].sum(), field.encoding.table)[0]
    torch.testing.assert_close(ga, gb, atol=1e-5, rtol=1e-4)
    # Threshold 0.02: fewer colour evaluations; each channel is off by at most the skipped weights' sum.
    eps = 0.02
    fast = render_rays(o, d, field, RenderSettings(**kw, colour_eps=eps))
    assert int(fast["n_evals_colour"]) < int(fast["n_evals"])
    w = ref["weights"]
    bound = (w * (w <= eps)).sum(-1)
    assert bool(((fast["rgb"] - ref["rgb"]).abs().max(-1).values <= bound + 1e-6).all())
    torch.testing.assert_close(fast["opacity"], ref["opacity"], atol=1e-6, rtol=1e-5)
    with pytest.raises(ValueError, match="split_colour"):
        render_rays(o, d, plain, RenderSettings(**kw, split_colour=True))
    forced = render_rays(o, d, field, RenderSettings(**kw, split_colour=False))
    assert int(forced["n_evals_colour"]) == int(forced["n_evals"])


def _ball_coverage(K, c2w, S: int) -> torch.Tensor:
    """Fraction of each pixel's S x S stratified sample points whose ray hits the ball (exact ray-sphere test)."""
    from codesign.geometry.camera import pixel_rays

    sub = (torch.arange(S, dtype=torch.float64) + 0.5) / S
    vv, uu = torch.meshgrid(torch.arange(K.height, dtype=torch.float64), torch.arange(K.width, dtype=torch.float64), indexing="ij")
    pu, pv = torch.broadcast_tensors(uu[:, :, None, None] + sub[None, None, None, :], vv[:, :, None, None] + sub[None, None, :, None])
    pts = torch.stack([pu, pv], -1)  # (H, W, S, S, 2)
    o, d = pixel_rays(K, c2w.double(), pixels=pts)
    b = (o * d).sum(-1)
    hit = (b * b - ((o * o).sum(-1) - RADIUS**2)) > 0
    return hit.double().mean((-1, -2)).float()


def test_supersampled_render_is_the_pixel_area_integral(scene):
    K, c2w = scene.intrinsics[0], scene.c2w[0]
    bg = torch.tensor(scene.background)
    truth = _ball_coverage(K, c2w, 16)  # the pixel's true coverage, to 1/256
    one = render_image(ball_field(), K, c2w, RenderSettings(background=bg, **KW))
    four = render_image(ball_field(), K, c2w, RenderSettings(background=bg, **KW), supersample=4)
    assert four["rgb"].shape == (24, 24, 3) and four["opacity"].shape == (24, 24)
    rim = (truth > 0) & (truth < 1)
    assert rim.sum() > 20
    # One ray per pixel is a point sample (0 or 1 on the rim); 4 x 4 rays follow the coverage.
    err_one = float((one["opacity"] - truth)[rim].abs().mean())
    err_four = float((four["opacity"] - truth)[rim].abs().mean())
    assert err_four < 0.1 and err_four < err_one / 3, (err_one, err_four)
    torch.testing.assert_close(four["opacity"], _ball_coverage(K, c2w, 4), atol=0.02, rtol=0)
    # Interior pixels: the average of 16 samples of a smooth colour is close to the centre sample.
    inner = truth == 1
    assert float((four["rgb"] - one["rgb"])[inner].abs().max()) < 0.05
    # Boxes and pixel subsets give the same supersampled values.
    box = render_image(ball_field(), K, c2w, RenderSettings(background=bg, **KW), box=(3, 5, 20, 11), supersample=4)
    torch.testing.assert_close(box["opacity"], four["opacity"][5:11, 3:20])
    pix = torch.tensor([[0, 0], [12, 12], [23, 7]])
    sub = render_image(ball_field(), K, c2w, RenderSettings(background=bg, **KW), pixels=pix, supersample=4)
    torch.testing.assert_close(sub["rgb"], four["rgb"][pix[:, 1], pix[:, 0]])
    with pytest.raises(ValueError, match="supersample"):
        render_image(ball_field(), K, c2w, RenderSettings(**KW), supersample=0)
