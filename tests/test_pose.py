"""Pose-refinement plug-in: exact identity at step 0, consistency of rays and poses, photometric refinement
with an exact (analytic) field, schedules, evaluation and the optional priors."""

from __future__ import annotations

import math

import pytest
import torch

from codesign.data.types import Frame, ViewDataset
from codesign.fields.encoding import c2f_weights
from codesign.fields.grid import GridField, GridMLPSpec, GridSpec
from codesign.fields.nerf_mlp import NerfLayers, NerfMLP
from codesign.geometry.align import pose_errors
from codesign.geometry.camera import Intrinsics, invert_pose, pixel_rays
from codesign.geometry.lie import se3_exp
from codesign.optim.callbacks import StepSnapshot
from codesign.optim.train import train_field, train_settings
from codesign.pose import evaluate as pose_eval
from codesign.pose import (
    AppearanceTransform,
    CoarseToFine,
    DepthPriorLoss,
    GridCoarseToFine,
    PhotometricSchedule,
    PoseLRSchedule,
    PoseWarmup,
    PoseRefiner,
    align_scale_shift,
    c2f_rho,
    find_encodings,
    grouped_scale_shift_invariant_depth_loss,
    init_test_poses,
    optimize_poses_photometric,
    pose_metrics,
    pose_metrics_modulo_spin,
    refine_frame_poses,
    refine_object_pose,
    scale_shift_invariant_depth_loss,
)
from codesign.render.renderer import RenderSettings, render_image, render_rays

# An analytic textured ellipsoid: the exact "field" the refinement tests align to.
_AXES = torch.tensor([0.05, 0.035, 0.025])
AABB = torch.tensor([[-0.06] * 3, [0.06] * 3])
KW = dict(near=0.0, far=10.0, aabb=AABB, n_samples=24)


def blob(x, d):
    r = (x / _AXES.to(x)).norm(dim=-1)
    sigma = 300.0 * torch.sigmoid((1.0 - r) / 0.05)
    phase = torch.tensor([0.0, 2.0, 4.0], dtype=x.dtype)
    rgb = 0.5 + 0.4 * torch.sin(120.0 * x + phase) * torch.cos(90.0 * x[:, [1, 2, 0]])
    return sigma, rgb


def look_at(eye, dtype=torch.float32) -> torch.Tensor:
    eye = torch.as_tensor(eye, dtype=dtype)
    back = eye / eye.norm()
    right = torch.linalg.cross(torch.tensor([0.0, 0.0, 1.0], dtype=dtype), back)
    right = right / right.norm()
    c2w = torch.eye(4, dtype=dtype)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, torch.linalg.cross(back, right), back, eye
    return c2w


def orbit(n: int, dist: float = 0.16, dtype=torch.float32) -> torch.Tensor:
    angles = [(0.3 + 1.7 * i, 0.5 * math.sin(2.1 * i)) for i in range(n)]
    eyes = [[dist * math.cos(a) * math.cos(e), dist * math.sin(a) * math.cos(e), dist * math.sin(e)] for a, e in angles]
    return torch.stack([look_at(e, dtype) for e in eyes])


def render_set(c2w: torch.Tensor, K: Intrinsics) -> tuple[torch.Tensor, torch.Tensor]:
    outs = [render_image(blob, K, c, RenderSettings(**KW)) for c in c2w]
    return torch.stack([o["rgb"] for o in outs]), torch.stack([o["opacity"] for o in outs]).clamp(0, 1)


def noisy(c2w: torch.Tensor, rot: float, trans: float, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xi = torch.cat([torch.randn(c2w.shape[0], 3, generator=g) * trans, torch.randn(c2w.shape[0], 3, generator=g) * rot], -1)
    return c2w @ se3_exp(xi)


# --- PoseRefiner -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["camera", "object"])
@pytest.mark.parametrize("pivot", [None, [0.01, -0.02, 0.03]])
def test_refiner_starts_as_exact_identity_with_finite_gradient(mode, pivot, dtype):
    K = Intrinsics.from_fov(0.8, 6, 5)
    poses = orbit(3, dtype=dtype)
    ref = PoseRefiner(3, mode=mode, poses=poses, pivot=None if pivot is None else torch.tensor(pivot)).to(dtype)
    o, d = zip(*(pixel_rays(K, p) for p in poses))
    o, d = torch.cat([x.reshape(-1, 3) for x in o]), torch.cat([x.reshape(-1, 3) for x in d])
    idx = torch.arange(3).repeat_interleave(30)
    o2, d2 = ref(idx, o, d)
    assert o2.equal(o) and d2.equal(d)
    assert ref.corrected_poses().equal(poses)
    ((o2 * 1.3 + d2 * 0.7).sum() + (o2**2).sum()).backward()
    assert ref.delta.grad is not None and bool(torch.isfinite(ref.delta.grad).all())
    assert float(ref.delta.grad.abs().sum()) > 0


@pytest.mark.parametrize("mode", ["camera", "object"])
@pytest.mark.parametrize("pivot", [None, [0.01, -0.02, 0.03]])
@pytest.mark.parametrize("tscale", [1.0, 0.3])
def test_corrected_rays_are_those_of_the_corrected_poses(mode, pivot, tscale):
    """The ray transform and corrected_poses() describe the same cameras (the convention is consistent)."""
    K = Intrinsics.from_fov(0.8, 6, 5)
    c2w = orbit(3, dtype=torch.float64)
    poses = c2w if mode == "camera" else invert_pose(c2w)  # object mode stores obj2cam; rays use cam2obj
    ref = PoseRefiner(3, mode=mode, poses=poses, pivot=None if pivot is None else torch.tensor(pivot),
                      translation_scale=tscale).double()
    with torch.no_grad():
        ref.delta.copy_(torch.randn(3, 6, dtype=torch.float64) * 0.2)
    new = ref.corrected_poses()
    if pivot is None and mode == "camera":  # plain BARF form: c2w @ exp([tscale * rho, w])
        xi = torch.cat([ref.delta[:, :3] * tscale, ref.delta[:, 3:]], -1).detach()
        torch.testing.assert_close(new, c2w @ se3_exp(xi), atol=1e-12, rtol=0)
    for i in range(3):
        o, d = pixel_rays(K, c2w[i])
        o2, d2 = ref(torch.full((o.numel() // 3,), i), o.reshape(-1, 3), d.reshape(-1, 3))
        o3, d3 = pixel_rays(K, new[i] if mode == "camera" else invert_pose(new[i]))
        torch.testing.assert_close(o2, o3.reshape(-1, 3), atol=1e-12, rtol=0)
        torch.testing.assert_close(d2, d3.reshape(-1, 3), atol=1e-12, rtol=0)


def test_pivot_rotation_keeps_the_pivot_in_view_centre():
    """With the pivot at the look-at point, a pure rotation correction orbits the camera about it."""
    c2w = orbit(1, dtype=torch.float64)
    ref = PoseRefiner(1, mode="camera", poses=c2w, pivot=torch.zeros(3)).double()
    with torch.no_grad():
        ref.delta[0, 3:] = torch.tensor([0.05, -0.1, 0.02])
    new = ref.corrected_poses()[0]
    # The world origin was on the optical axis (-z) at distance 0.16; it still is.
    p_cam = invert_pose(new)[:3, :3] @ torch.zeros(3, dtype=torch.float64) + invert_pose(new)[:3, 3]
    torch.testing.assert_close(p_cam, torch.tensor([0.0, 0.0, -0.16], dtype=torch.float64), atol=1e-9, rtol=0)


def test_refiner_bad_input():
    with pytest.raises(ValueError, match="needs poses"):
        PoseRefiner(2, mode="camera")
    with pytest.raises(ValueError, match=r"\(2, 4, 4\)"):
        PoseRefiner(2, mode="camera", poses=torch.eye(4).repeat(3, 1, 1))
    ref = PoseRefiner(2, mode="object")
    with pytest.raises(ValueError, match="view_idx must lie"):
        ref(torch.tensor([0, 2]), torch.zeros(2, 3), torch.ones(2, 3))


def test_train_field_step_zero_is_unchanged_by_the_refiner():
    """One training step with the zero-initialised refiner plugged in updates the field exactly as without it."""
    K = Intrinsics.from_fov(0.8, 8, 8)
    c2w = orbit(2)
    images, masks = render_set(c2w, K)
    ds = ViewDataset(images=images, intrinsics=[K] * 2, c2w=c2w, masks=masks, aabb=AABB)
    params = []
    for use in (False, True):
        torch.manual_seed(0)
        field = GridField(aabb=AABB, grid=GridSpec(n_levels=2, n_features=2, base_res=4, finest_res=8,
                                                   log2_table_size=None, backend="torch"), mlp=GridMLPSpec(hidden=8))
        ref = PoseRefiner(2, mode="camera", poses=c2w, pivot=torch.zeros(3))
        kw = dict(ray_transform=ref, extra_param_groups=[ref.param_group(1e-3)]) if use else {}
        train_field(field, ds, **train_settings(steps=1, batch_rays=64, n_samples=8, occupancy=False, progress=False, **kw))
        params.append(torch.cat([p.detach().reshape(-1) for p in field.parameters()]))
        if use:
            assert bool(torch.isfinite(ref.delta).all()) and float(ref.delta.detach().abs().max()) > 0
    assert params[0].equal(params[1])


# --- photometric refinement with a frozen, exact field ----------------------------------------------------------


def test_zero_noise_no_drift():
    """At the true poses the residual is zero (to float rounding), so refinement leaves the poses in place:
    no drift beyond 0.05 deg and 0.1 mm (0.1 % of the object), though Adam rescales even rounding-level gradients."""
    K = Intrinsics.from_fov(math.radians(40), 12, 12)
    c2w = orbit(2)
    images, _ = render_set(c2w, K)
    refiner = PoseRefiner(2, mode="camera", poses=c2w, pivot=torch.zeros(3))
    res = optimize_poses_photometric(blob, refiner, [K] * 2, list(images), render_kw=KW, backgrounds=torch.zeros(3),
                                     schedule=PhotometricSchedule(steps=8, lr=3e-3, n_rays=128))
    rot, trans = pose_errors(res.poses, c2w)
    assert float(rot.max()) < 0.05 and float(trans.max()) < 1e-4
    assert max(res.losses) < 1e-10


def test_test_time_optimisation_recovers_a_perturbed_view():
    K = Intrinsics.from_fov(math.radians(40), 20, 20)
    c2w = orbit(1)
    images, masks = render_set(c2w, K)
    start = noisy(c2w, rot=0.03, trans=0.002, seed=3)
    views = ViewDataset(images=images, intrinsics=[K], c2w=c2w, masks=masks, aabb=AABB)
    out = pose_eval.test_time_optimize(blob, views, start, render_kw=KW,
                                       schedule=PhotometricSchedule(steps=30, lr=4e-3, lr_end=5e-4, n_rays=256))
    rot0, tr0 = pose_errors(start, c2w)
    rot1, tr1 = pose_errors(out, c2w)
    assert float(rot1[0]) < 0.5 * float(rot0[0])
    assert float(tr1[0]) < float(tr0[0]) + 1e-3


def test_refine_object_pose_in_a_frame():
    K = Intrinsics.from_fov(math.radians(40), 20, 20)
    cam2obj = orbit(1)[0]
    obj2cam = invert_pose(cam2obj)
    g = torch.Generator().manual_seed(1)
    background = torch.rand(20, 20, 3, generator=g) * 0.3 + 0.6
    out = render_image(blob, K, cam2obj, RenderSettings(background=background, **KW))
    frame = Frame(background=background, K=K, obj2cam=obj2cam, mask=(out["opacity"] > 0.5).float(), image=out["rgb"])
    start = obj2cam @ se3_exp(torch.tensor([0.004, -0.003, 0.002, 0.04, -0.03, 0.03]))
    noisy_frame = Frame(background=background, K=K, obj2cam=start, mask=frame.mask, image=frame.image)
    schedule = PhotometricSchedule(steps=45, lr=1e-2, lr_end=1e-3, n_rays=256)
    refined = refine_object_pose(blob, noisy_frame, schedule=schedule, aabb=AABB, n_samples=24)
    rot0, tr0 = pose_errors(start[None], obj2cam[None])
    rot1, tr1 = pose_errors(refined[None], obj2cam[None])
    # 3.3 deg / 5.4 mm -> about 1.5 deg / 1 mm in 45 steps on this 20x20 frame (a weakly curved valley).
    assert float(rot1[0]) < 0.6 * float(rot0[0])
    assert float(tr1[0]) < 0.5 * float(tr0[0])


def test_refine_object_pose_needs_the_image():
    K = Intrinsics.from_fov(0.8, 8, 8)
    frame = Frame(background=torch.zeros(8, 8, 3), K=K, obj2cam=torch.eye(4), mask=torch.ones(8, 8))
    with pytest.raises(ValueError, match="has no image"):
        refine_object_pose(blob, frame, schedule=PhotometricSchedule(steps=1, lr=1e-3), aabb=AABB)


# --- schedules --------------------------------------------------------------------------------------------------


def test_coarse_to_fine_ramp_on_the_field_encodings():
    field = NerfMLP(aabb=AABB, layers=NerfLayers(width=16, n_layers=2, skips=()))
    encs = find_encodings(field)
    assert len(encs) == 2  # positions (L=10) and directions (L=4)
    c2f = CoarseToFine(field)
    assert all(float(e.rho) == 0.0 for e in encs)  # step 0 starts coarse
    for progress, frac in [(0.05, 0.0), (0.1, 0.0), (0.3, 0.5), (0.5, 1.0), (0.9, 1.0)]:
        c2f.on_step(StepSnapshot(step=0, progress=progress, loss=0.0, psnr=0.0, elapsed=0.0, lr=1e-3))
        for e in encs:
            assert float(e.rho) == pytest.approx(frac * e.n_freqs)
    # Seed 000 eq. 3 at rho = 5.5 with L = 10: bands 0..4 open, band 5 half open, the rest closed.
    pe = encs[0]
    c2f_fixed = CoarseToFine([pe], L=10)
    c2f_fixed.on_step(StepSnapshot(step=0, progress=0.1 + 0.4 * 0.55, loss=0.0, psnr=0.0, elapsed=0.0, lr=1e-3))
    w = pe.weights()
    torch.testing.assert_close(w, torch.tensor([1.0] * 5 + [0.5] + [0.0] * 4, dtype=w.dtype), atol=1e-9, rtol=0)
    torch.testing.assert_close(w, c2f_weights(5.5, 10), atol=1e-12, rtol=0)
    c2f.on_end(None)
    assert all(float(e.rho) == e.n_freqs for e in encs)
    with pytest.raises(ValueError, match="start < end"):
        c2f_rho(0.2, 10, start=0.5, end=0.1)


def test_pose_lr_schedule_drives_the_optimizer():
    ref = PoseRefiner(2, mode="object")
    group = ref.param_group(lr=1.0)
    opt = torch.optim.Adam([group])
    sched = PoseLRSchedule(group, lr_start=1e-3, lr_end=1e-5)
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-3)
    sched.on_step(StepSnapshot(step=0, progress=0.5, loss=0.0, psnr=0.0, elapsed=0.0, lr=0.0))
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-4)
    sched.on_step(StepSnapshot(step=0, progress=1.0, loss=0.0, psnr=0.0, elapsed=0.0, lr=0.0))
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-5)


# --- evaluation -----------------------------------------------------------------------------------------------


def test_pose_metrics_ignore_a_similarity_and_measure_errors():
    true = orbit(6, dtype=torch.float64)
    S = se3_exp(torch.tensor([0.3, -0.1, 0.2, 0.4, 0.1, -0.7], dtype=torch.float64))
    moved = S @ true
    moved[:, :3, 3] *= 1.7  # a global scale as well
    m = pose_metrics(moved, true, object_size=0.1)
    assert m.rot_mean_deg < 1e-6 and m.trans_mean < 1e-8 and m.scale == pytest.approx(1 / 1.7)
    # One camera turned by 1 degree about its own centre: mean error 1/6 degree, median 0.
    bent = true.clone()
    bent[2] = bent[2] @ se3_exp(torch.tensor([0, 0, 0, 0, 0, math.radians(1.0)], dtype=torch.float64))
    m = pose_metrics(bent, true, object_size=0.1)
    assert m.rot_mean_deg == pytest.approx(1.0 / 6.0, abs=1e-6) and m.rot_median_deg < 1e-6
    with pytest.raises(ValueError, match="object_size"):
        pose_metrics(true, true, object_size=0.0)


def test_init_test_poses_maps_true_poses_into_the_refined_frame():
    true = orbit(7, dtype=torch.float64)
    S = se3_exp(torch.tensor([0.1, 0.2, -0.1, -0.3, 0.2, 0.5], dtype=torch.float64))
    est = S @ true
    est[:, :3, 3] *= 0.8
    init = init_test_poses(est[:5], true[:5], true[5:])
    torch.testing.assert_close(init, est[5:], atol=1e-10, rtol=0)


def test_heldout_psnr_is_high_at_the_true_pose_and_lower_off_it():
    K = Intrinsics.from_fov(math.radians(40), 12, 12)
    c2w = orbit(1)
    images, _ = render_set(c2w, K)
    views = ViewDataset(images=images, intrinsics=[K], c2w=c2w, aabb=AABB)
    good = pose_eval.heldout_psnr(blob, views, c2w, render_kw=KW)[0]
    bad = pose_eval.heldout_psnr(blob, views, noisy(c2w, 0.05, 0.005), render_kw=KW)[0]
    assert good > 60.0 and bad < good - 20.0


# --- priors ----------------------------------------------------------------------------------------------------


def test_depth_prior_is_invariant_to_scale_and_shift_of_the_prior(dtype):
    g = torch.Generator().manual_seed(0)
    pred = torch.rand(2, 50, generator=g, dtype=dtype) + 0.2
    prior = pred * 0.9 + 0.05 * torch.randn(2, 50, generator=g, dtype=dtype)
    mask = (torch.rand(2, 50, generator=g) > 0.2).to(dtype)
    for kind in ("l2", "l1"):
        base = scale_shift_invariant_depth_loss(pred, prior, mask, kind=kind)
        assert float(base) > 0
        for a, b in [(3.0, -2.0), (0.01, 5.0), (-2.0, 1.0)]:
            torch.testing.assert_close(scale_shift_invariant_depth_loss(pred, a * prior + b, mask, kind=kind), base,
                                       atol=1e-5 if dtype == torch.float32 else 1e-12, rtol=1e-4)
    # An exact affine prior costs nothing; the fitted scale/shift are recovered.
    s, t = align_scale_shift(pred, (pred - 0.5) / 4.0)
    torch.testing.assert_close(s, torch.full((2,), 4.0, dtype=dtype), atol=1e-4, rtol=0)
    torch.testing.assert_close(t, torch.full((2,), 0.5, dtype=dtype), atol=1e-4, rtol=0)
    # A constant prior cannot fix a scale: s = 0, finite loss and gradient.
    p = pred.clone().requires_grad_(True)
    loss = scale_shift_invariant_depth_loss(p, torch.ones_like(pred))
    loss.backward()
    assert torch.isfinite(loss) and bool(torch.isfinite(p.grad).all())


def test_grouped_depth_prior_matches_per_image_alignment():
    g = torch.Generator().manual_seed(1)
    pred = torch.rand(90, generator=g, dtype=torch.float64) + 0.5
    group = torch.arange(3).repeat_interleave(30)[torch.randperm(90, generator=g)]
    prior = torch.empty_like(pred)
    for i, (a, b) in enumerate([(2.0, 1.0), (-0.5, 3.0), (10.0, -4.0)]):
        sel = group == i
        prior[sel] = a * pred[sel] + b + 0.01 * torch.randn(int(sel.sum()), generator=g, dtype=torch.float64)
    grouped = grouped_scale_shift_invariant_depth_loss(pred, prior, group)
    per = torch.stack([scale_shift_invariant_depth_loss(pred[group == i], prior[group == i]) for i in range(3)])
    torch.testing.assert_close(grouped, per.mean(), atol=1e-14, rtol=1e-10)  # equal group sizes
    batch = {"depth": prior.abs() + 0.1, "view_idx": group}
    loss = DepthPriorLoss(weight=2.0)(batch, {"zdepth": pred})
    ref = 2.0 * grouped_scale_shift_invariant_depth_loss(pred, prior.abs() + 0.1, group)
    torch.testing.assert_close(loss, ref)
    with pytest.raises(ValueError, match="no depth maps"):
        DepthPriorLoss()({"view_idx": group}, {"zdepth": pred})


def test_appearance_transform_starts_at_identity_and_fits_a_colour_change():
    app = AppearanceTransform(3)
    rgb = torch.rand(40, 3)
    idx = torch.arange(3).repeat_interleave(14)[:40]
    assert app(idx, rgb).equal(rgb)
    assert float(app.penalty().detach()) == 0.0
    # Image 1 is darker and bluer: the transform learns it, the others stay at identity.
    target = rgb.clone()
    sel = idx == 1
    target[sel] = rgb[sel] * torch.tensor([0.8, 0.8, 0.9]) + torch.tensor([0.0, 0.0, 0.05])
    opt = torch.optim.Adam(app.parameters(), lr=0.02)
    for _ in range(300):
        loss = ((app(idx, rgb) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 1e-5
    A = app.matrix.detach()
    assert float(A[0].abs().max()) < 1e-2 and float(A[1].abs().max()) > 0.05


# --- grid coarse-to-fine, pose warm-up ----------------------------------------------------------------------


def _snap(progress: float) -> StepSnapshot:
    return StepSnapshot(step=0, progress=progress, loss=0.0, psnr=0.0, elapsed=0.0, lr=1e-3)


def test_grid_coarse_to_fine_closes_the_fine_levels_then_restores_the_field():
    torch.manual_seed(0)
    field = GridField(aabb=AABB, grid=GridSpec(n_levels=4, n_features=2, base_res=4, finest_res=16, backend="torch"))
    with torch.no_grad():
        field.encoding.table.uniform_(-1.0, 1.0)
    u = torch.rand(50, 3)
    full = field.encoding(u)
    c2f = GridCoarseToFine(field, start=0.1, end=0.5)
    coarse = field.encoding(u)
    torch.testing.assert_close(coarse[:, :2], full[:, :2])  # the coarsest level is always on
    assert float(coarse[:, 2:].detach().abs().max()) == 0.0  # the finer levels are closed at step 0
    c2f.on_step(_snap(0.3))  # rho = 1.5 of 3: level 1 open, level 2 half open, level 3 closed
    half = field.encoding(u)
    torch.testing.assert_close(half[:, :4], full[:, :4])
    torch.testing.assert_close(half[:, 4:6], 0.5 * full[:, 4:6])
    assert float(half[:, 6:].detach().abs().max()) == 0.0
    c2f.on_end(None)
    assert field.encoding(u).equal(full)  # hooks removed: exactly the unwindowed field
    with pytest.raises(ValueError, match="no GridEncoding"):
        GridCoarseToFine(NerfMLP(aabb=AABB, layers=NerfLayers(width=8, n_layers=2, skips=())))


def test_pose_warmup_keeps_the_poses_fixed_then_frees_them():
    c2w = orbit(2)
    ref = PoseRefiner(2, mode="camera", poses=c2w)
    warm = PoseWarmup(ref, until=0.25)
    o, d = torch.randn(4, 3), torch.nn.functional.normalize(torch.randn(4, 3), dim=-1)
    idx = torch.tensor([0, 1, 0, 1])
    o2, _ = ref(idx, o, d)
    assert ref.frozen and not o2.requires_grad  # no gradient reaches delta while frozen
    warm.on_step(_snap(0.25))
    o3, d3 = ref(idx, o, d)
    (o3.sum() + d3.sum()).backward()
    assert not ref.frozen and ref.delta.grad is not None and bool(torch.isfinite(ref.delta.grad).all())
    with pytest.raises(ValueError, match="until"):
        PoseWarmup(ref, until=1.0)


# --- object-pose refinement of scene frames (the pipeline hook) -----------------------------------------------


def _frames(n: int, res: int = 20) -> tuple[list[Frame], list[Frame]]:
    K = Intrinsics.from_fov(math.radians(40), res, res)
    g = torch.Generator().manual_seed(4)
    true, noisy_frames = [], []
    for i, cam2obj in enumerate(orbit(n)):
        background = torch.rand(res, res, 3, generator=g) * 0.3 + 0.6
        out = render_image(blob, K, cam2obj, RenderSettings(background=background, **KW))
        obj2cam = invert_pose(cam2obj)
        mask = (out["opacity"] > 0.5).float()
        xi = torch.cat([(torch.rand(3, generator=g) - 0.5) * 0.008, (torch.rand(3, generator=g) - 0.5) * 0.08])
        true.append(Frame(background=background, K=K, obj2cam=obj2cam, mask=mask, image=out["rgb"], name=f"f{i}"))
        noisy_frames.append(Frame(background=background, K=K, obj2cam=obj2cam @ se3_exp(xi), mask=mask,
                                  image=out["rgb"], name=f"f{i}"))
    return true, noisy_frames


def test_refine_frame_poses_brings_noisy_frames_closer_to_the_true_pose():
    true, noisy_frames = _frames(2)
    refined, summary = refine_frame_poses(blob, noisy_frames, aabb=AABB, n_samples=24,
                                          schedule=PhotometricSchedule(steps=45, lr=1e-2, lr_end=1e-3, n_rays=256))
    assert summary["frames"] == 2 and summary["mean_change_deg"] > 0
    for t, n, r in zip(true, noisy_frames, refined):
        rot0, tr0 = pose_errors(n.obj2cam[None], t.obj2cam[None])
        rot1, tr1 = pose_errors(r.obj2cam[None], t.obj2cam[None])
        assert float(rot1[0]) < 0.7 * float(rot0[0]) and float(tr1[0]) < 0.7 * float(tr0[0])
        assert r.name == n.name and r.image is n.image and r.mask is n.mask  # only the pose changes
    no_image = [Frame(background=n.background, K=n.K, obj2cam=n.obj2cam, mask=n.mask, name="bare")]
    with pytest.raises(ValueError, match="bare.*no image"):
        refine_frame_poses(blob, no_image, aabb=AABB, schedule=PhotometricSchedule(steps=1))


def test_refine_object_pose_config_option_and_cli_flag(monkeypatch, capsys):
    from codesign import cli, pipeline
    from codesign.config import config_from_dict
    from codesign.errors import InputError

    assert config_from_dict({}).optimize.refine_object_pose is False  # off by default
    cfg = config_from_dict({"optimize": {"refine_object_pose": True, "refine_object_pose_steps": 40}})
    assert cfg.optimize.refine_object_pose is True and cfg.optimize.refine_object_pose_steps == 40
    with pytest.raises(InputError, match="refine_object_pose"):
        config_from_dict({"optimize": {"refine_object_pose": "yes"}})
    with pytest.raises(InputError, match="refine_object_pose_steps"):
        config_from_dict({"optimize": {"refine_object_pose_steps": 0}})
    seen = {}
    monkeypatch.setattr(pipeline, "run_optimize", lambda scene, **kw: seen.update(kw) or "r.html")
    assert cli.main(["optimize", "s.toml", "--refine-object-pose"]) == 0
    assert seen["overrides"].tables["optimize"] == {"refine_object_pose": True}


def test_optimize_pipeline_refines_the_frames_object_poses_before_codesign(tmp_path, monkeypatch):
    """``[optimize] refine_object_pose = true``: the frames co-design and evaluation see are the refined ones."""
    import json

    from codesign import pipeline
    from codesign.config import DEFAULT_SCENE
    from codesign.data.types import FrameSet

    true, noisy_frames = _frames(2)

    class _Stop(Exception):
        pass

    seen = {}

    def stop(scene, base, aabb, frames, estimator, *args, **kw):
        seen["heldout"] = frames
        raise _Stop

    class _Blob(torch.nn.Module):  # a base field is a module (BaseModel.field); this one has no parameters
        def forward(self, x, d):
            return blob(x, d)

    base = pipeline.BaseModel(field=_Blob(), kind="fast", occupancy=None, n_samples=24, n_importance=0)
    monkeypatch.setattr(pipeline, "build_frames", lambda scene: FrameSet(train=noisy_frames[:1], heldout=noisy_frames[1:]))
    monkeypatch.setattr(pipeline, "load_scene_estimator", lambda scene: object())
    monkeypatch.setattr(pipeline, "_stage_base", lambda scene, run, ckpt, quiet: (base, AABB))
    monkeypatch.setattr(pipeline, "heldout_scores", stop)
    ov = {"optimize": {"refine_object_pose": True, "refine_object_pose_steps": 45}}
    with pytest.raises(_Stop):
        pipeline.run_optimize(DEFAULT_SCENE, out=tmp_path / "run", quiet=True, overrides=ov)
    (got,) = seen["heldout"]
    rot0, tr0 = pose_errors(noisy_frames[1].obj2cam[None], true[1].obj2cam[None])
    rot1, tr1 = pose_errors(got.obj2cam[None], true[1].obj2cam[None])
    assert float(rot1[0]) < 0.7 * float(rot0[0]) and float(tr1[0]) < 0.7 * float(tr0[0])
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["pose"]["train"]["frames"] == 1 and metrics["pose"]["heldout"]["mean_change_deg"] > 0
    # Off (the default): the frames pass through untouched.
    with pytest.raises(_Stop):
        pipeline.run_optimize(DEFAULT_SCENE, out=tmp_path / "run2", quiet=True)
    assert seen["heldout"][0].obj2cam.equal(noisy_frames[1].obj2cam)


def test_pose_metrics_modulo_spin_forgives_only_turns_about_the_symmetry_axis():
    c2w = orbit(6, dtype=torch.float64)  # cameras around the origin, world z up
    centre = torch.zeros(3, dtype=torch.float64)
    angles = torch.tensor([0.0, 0.05, -0.04, 0.08, 0.02, -0.06], dtype=torch.float64)
    spun = []
    for a, T in zip(angles, c2w):
        Rz = torch.eye(4, dtype=torch.float64)
        Rz[:2, :2] = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)
        spun.append(Rz @ T)  # each camera orbited about the z axis by its own angle
    spun = torch.stack(spun)
    plain = pose_metrics(spun, c2w, object_size=0.1)
    mod = pose_metrics_modulo_spin(spun, c2w, object_size=0.1, centre=centre)
    assert plain.rot_mean_deg > 1.0 and plain.trans_mean > 0.02
    # Alternating alignment and despin leaves a small bias (~0.07 deg here, for spins of up to 4.6 deg).
    assert mod.rot_mean_deg < 0.1 and mod.trans_mean < 0.002
    # A tilt (about a horizontal axis) is not forgiven.
    tilted = c2w @ se3_exp(torch.tensor([0.0, 0.0, 0.0, 0.03, 0.0, 0.0], dtype=torch.float64))
    assert pose_metrics_modulo_spin(tilted, c2w, object_size=0.1, centre=centre).rot_mean_deg > 0.5
    with pytest.raises(ValueError, match="axis"):
        pose_metrics_modulo_spin(spun, c2w, object_size=0.1, centre=centre, axis=(0.0, 0.0, 0.0))


def test_pose_gradient_through_the_renderer_matches_finite_differences():
    """The photometric loss's gradient w.r.t. the pose twists (autograd through rays, sampling and compositing)
    agrees with central finite differences of the same rendering (float64, pivot and translation scale on)."""
    K = Intrinsics.from_fov(math.radians(40), 12, 12)
    c2w = orbit(2)
    images, _ = render_set(c2w, K)
    start = noisy(c2w, rot=0.02, trans=0.002, seed=5).double()
    ref = PoseRefiner(2, mode="camera", poses=start, pivot=torch.zeros(3, dtype=torch.float64),
                      translation_scale=0.16).double()
    rays = [pixel_rays(K, start[i]) for i in range(2)]
    o = torch.cat([r[0].reshape(-1, 3) for r in rays])
    d = torch.cat([r[1].reshape(-1, 3) for r in rays])
    idx = torch.arange(2).repeat_interleave(144)
    target = images.reshape(-1, 3).double()
    kw = dict(near=0.0, far=10.0, aabb=AABB.double(), n_samples=64, early_stop_eps=0.0)

    def loss() -> torch.Tensor:
        oo, dd = ref(idx, o, d)
        return ((render_rays(oo, dd, blob, RenderSettings(**kw))["rgb"] - target) ** 2).mean()

    loss().backward()
    fd = torch.zeros(2, 6, dtype=torch.float64)
    with torch.no_grad():
        for i in range(2):
            for k in range(6):
                ref.delta[i, k] += 1e-5
                up = loss()
                ref.delta[i, k] -= 2e-5
                down = loss()
                ref.delta[i, k] += 1e-5
                fd[i, k] = (up - down) / 2e-5
    cos = torch.nn.functional.cosine_similarity(ref.delta.grad, fd, dim=1)
    assert bool((cos > 0.99).all()), (ref.delta.grad, fd)
    # The size too, not only the direction (a gradient off by a constant factor has cosine 1): the relative error
    # of each camera's 6-vector is under 1 % (measured: 4e-5 and 2.3e-3; a wrong scale is far outside).
    rel = (ref.delta.grad - fd).norm(dim=1) / fd.norm(dim=1)
    assert bool((rel < 1e-2).all()), (rel, ref.delta.grad, fd)
