"""Staged joint field + pose training (codesign.pose.joint) and the partial grid window it uses."""

from __future__ import annotations

import math

import pytest
import torch

from codesign.data.types import ViewDataset
from codesign.fields.grid import GridField, GridMLPSpec, GridSpec
from codesign.geometry.camera import Intrinsics
from codesign.optim.callbacks import StepSnapshot
from codesign.pose import GridCoarseToFine, PoseRefiner
from codesign.pose.joint import JointStage, blur_views, default_stages, train_joint

from tests._unchecked import unchecked
from tests.test_pose import AABB, orbit, render_set


def _snap(progress: float) -> StepSnapshot:
    return StepSnapshot(step=0, progress=progress, loss=0.0, psnr=0.0, elapsed=0.0, lr=0.0)


def _views(n: int = 3, res: int = 10) -> ViewDataset:
    K = Intrinsics.from_fov(math.radians(40), res, res)
    c2w = orbit(n)
    images, masks = render_set(c2w, K)
    return ViewDataset(images=images, intrinsics=[K] * n, c2w=c2w, masks=masks, aabb=AABB)


def _field() -> GridField:
    torch.manual_seed(0)
    return GridField(aabb=AABB, grid=GridSpec(n_levels=3, n_features=2, base_res=4, finest_res=16, log2_table_size=None,
                                              backend="torch"), mlp=GridMLPSpec(hidden=8))


def test_blur_views_keeps_mass_and_background_and_zero_is_a_copy():
    ds = _views()
    same = blur_views(ds, 0.0)
    assert same.images.equal(ds.images) and same.masks.equal(ds.masks) and same.images is not ds.images
    soft = blur_views(ds, 1.5)
    assert soft.images.shape == ds.images.shape and soft.masks.shape == ds.masks.shape
    assert soft.depths is None and soft.c2w.equal(ds.c2w)
    # A small square away from the border: the blur spreads it, keeps its total, and is symmetric.
    K = Intrinsics.from_fov(1.0, 21, 21)
    m = torch.zeros(1, 21, 21)
    m[0, 9:12, 9:12] = 1.0
    box = ViewDataset(images=m[..., None].expand(1, 21, 21, 3).clone(), intrinsics=[K], c2w=torch.eye(4)[None],
                      masks=m, aabb=AABB)
    b = blur_views(box, 1.5)
    torch.testing.assert_close(b.masks.sum(), m.sum(), rtol=1e-4, atol=0.0)
    assert float(b.masks.max()) < 1.0 and float(b.masks[0, 10, 6]) > 0.0 and float(b.masks[0, 10, 0]) == 0.0
    torch.testing.assert_close(b.masks[0], b.masks[0].T)
    torch.testing.assert_close(b.images[..., 0], b.masks)
    with pytest.raises(ValueError, match="sigma_px"):
        blur_views(ds, -1.0)


def test_partial_grid_window_opens_only_its_range():
    field = _field()
    with torch.no_grad():
        field.encoding.table.uniform_(-1.0, 1.0)
    u = torch.rand(20, 3)
    full = field.encoding(u)
    # levels 0..2, rho in [0, 2]: lo=0.5 -> level 1 fully open at the start, level 2 closed; hi=1 -> all open.
    c2f = GridCoarseToFine(field, start=0.0, end=1.0, lo=0.5, hi=1.0)
    start = field.encoding(u)
    torch.testing.assert_close(start[:, :4], full[:, :4])
    assert float(start[:, 4:].detach().abs().max()) == 0.0
    c2f.on_step(_snap(1.0))
    torch.testing.assert_close(field.encoding(u), full)
    c2f.on_end(None)
    with pytest.raises(ValueError, match="lo <= hi"):
        GridCoarseToFine(field, lo=0.8, hi=0.2)


def test_stage_validation_and_default_recipe():
    stages = default_stages(1000)
    assert sum(s.steps for s in stages) == 1000
    assert [s.blur_px for s in stages] == sorted((s.blur_px for s in stages), reverse=True)
    assert stages[-1].levels == (1.0, 1.0) and stages[-1].pose_lr_end < stages[0].pose_lr
    for bad in (dict(steps=0), dict(steps=5, blur_px=-1.0), dict(steps=5, levels=(0.6, 0.2)),
                dict(steps=5, pose_lr=0.0), dict(steps=5, pose_warmup=1.0), dict(steps=5, pose_dofs=(1.0,) * 5)):
        with unchecked(), pytest.raises(ValueError, match="JointStage"):
            JointStage(**bad)


def test_train_joint_runs_stages_moves_only_the_free_dofs_and_rejects_bad_input():
    ds = _views()
    field = _field()
    ref = PoseRefiner(len(ds), mode="camera", poses=ds.c2w, pivot=torch.zeros(3), translation_scale=0.16)
    seen = []

    class Log:
        def on_step(self, s):
            seen.append(s.step)

    dofs = (1.0, 1.0, 1.0, 0.0, 0.0, 1.0)  # orbit (w_x, w_y) fixed
    stages = [JointStage(3, blur_px=1.0, levels=(0.0, 0.5), pose_lr=1e-3, pose_lr_end=1e-3, pose_dofs=dofs),
              JointStage(2, pose_lr=1e-3, pose_lr_end=1e-4, pose_dofs=dofs)]
    results = train_joint(field, ds, ref, stages, callbacks=[Log()], batch_rays=64, n_samples=8, occupancy=False,
                          progress=False)
    assert [r.steps for r in results] == [3, 2]
    assert seen == list(range(5))  # steps numbered across stages
    d = ref.delta.detach()
    assert bool(torch.isfinite(d).all()) and float(d[:, :3].abs().max()) > 0
    assert float(d[:, 3:5].abs().max()) == 0.0 and float(d[:, 5].abs().max()) > 0
    assert not ref.delta._backward_hooks  # the dof hook is removed after its stage
    assert not field.encoding._forward_hooks  # and so are the window's hooks
    with pytest.raises(ValueError, match="set per stage"):
        train_joint(field, ds, ref, stages, steps=3)
    with pytest.raises(ValueError, match="camera-mode PoseRefiner"):
        train_joint(field, ds, PoseRefiner(2, mode="camera", poses=ds.c2w[:2]), stages)
    with pytest.raises(ValueError, match="at least one"):
        train_joint(field, ds, ref, [])


def test_default_stages_hold_the_orbit_in_their_first_stages_only():
    stages = default_stages(1000, hold_orbit=2)
    assert [s.pose_dofs for s in stages[:2]] == [(1.0, 1.0, 1.0, 0.0, 0.0, 1.0)] * 2
    assert all(s.pose_dofs == (1.0,) * 6 for s in stages[2:])
    assert [s.steps for s in stages] == [s.steps for s in default_stages(1000)]
    with pytest.raises(ValueError, match="hold_orbit"):
        default_stages(1000, hold_orbit=5)


def test_polish_poses_alternates_lm_rounds_with_field_refits_and_brings_cameras_closer():
    from codesign.geometry.align import pose_errors
    from codesign.geometry.lie import se3_exp
    from codesign.optim.train import OccupancySettings, RaySettings, TrainOutput, TrainSchedule, train_field
    from codesign.pose.recipes import PolishSchedule, polish_poses

    ds = _views(3, 20)
    field = _field()
    train_field(field, ds, TrainSchedule(steps=150, lr=2e-2), sampling=RaySettings(batch_rays=256, n_samples=16),
                occupancy=OccupancySettings(enabled=False), output=TrainOutput(progress=False))
    g = torch.Generator().manual_seed(2)
    start = ds.c2w @ se3_exp(torch.cat([torch.randn(3, 3, generator=g) * 0.002, torch.randn(3, 3, generator=g) * 0.04], -1))
    kw = dict(near=0.0, far=10.0, aabb=AABB, n_samples=16)
    out = polish_poses(field, ds, start, pivot=torch.zeros(3), translation_scale=0.16, render_kw=kw,
                       schedule=PolishSchedule(rounds=2, lm_iterations=4, field_steps=10, rays_per_view=None),
                       batch_rays=128, n_samples=16, occupancy=False, progress=False)
    assert len(out.rounds) == 2 and len(out.refits) == 1 and out.refits[0].steps == 10
    assert torch.equal(out.c2w, out.rounds[-1].c2w)
    before, after = pose_errors(start, ds.c2w)[0].mean(), pose_errors(out.c2w, ds.c2w)[0].mean()
    assert float(after) < 0.5 * float(before)  # from ~3 deg against a field fitted to the true poses
    with pytest.raises(ValueError, match="set by polish_poses"):
        polish_poses(field, ds, start, pivot=torch.zeros(3), translation_scale=0.16, render_kw=kw, steps=3)
    with pytest.raises(ValueError, match="rounds >= 1"):
        polish_poses(field, ds, start, pivot=torch.zeros(3), translation_scale=0.16, render_kw=kw,
                     schedule=PolishSchedule(rounds=0))



def test_cross_fit_poses_refines_each_fold_against_fields_that_never_saw_it(monkeypatch):
    import codesign.optim.train as train_mod
    from codesign.geometry.align import pose_errors
    from codesign.geometry.lie import se3_exp
    from codesign.optim.train import TrainResult
    from codesign.pose.recipes import CrossFitSchedule, FoldRefine, cross_fit_poses
    from tests.test_pose import KW, blob

    ds = _views(6, 20)
    g = torch.Generator().manual_seed(2)
    start = ds.c2w @ se3_exp(torch.cat([torch.randn(6, 3, generator=g) * 0.002, torch.randn(6, 3, generator=g) * 0.04], -1))
    trained_on = []

    def record(field, data, **kw):  # stands in for training: which images each fold's field was given
        trained_on.append([int(torch.nonzero((ds.images == im).flatten(1).all(1))[0]) for im in data.images])
        assert torch.equal(data.c2w, poses_now[0][trained_on[-1]])  # at the current poses
        return TrainResult(field=field, steps=kw["schedule"].steps, elapsed=0.0, loss=0.0, psnr=30.0, history=[], occupancy=None,
                           stopped_by="steps",
                           render_kwargs=dict(KW))

    class Exact(torch.nn.Module):  # the analytic scene: what a perfectly trained field would be
        def forward(self, x, d):
            return blob(x, d)

    monkeypatch.setattr(train_mod, "train_field", record)
    poses_now = [start]
    rounds = []

    def after_round(r, P):
        rounds.append(r)
        poses_now[0] = P.clone()

    out = cross_fit_poses(Exact, ds, start, pivot=torch.zeros(3), translation_scale=0.16,
                          schedule=CrossFitSchedule(folds=2, rounds=2, field_steps=5, callback=after_round),
                          refine=FoldRefine(lm_iterations=10, rays_per_view=None))
    assert out.folds == [[0, 2, 4], [1, 3, 5]]  # interleaved, disjoint, covering every camera
    assert trained_on == [[1, 3, 5], [0, 2, 4]] * 2  # each fold's field saw only the other fold
    assert rounds == [0, 1] and len(out.rounds) == 2 and all(len(lms) == 2 for lms in out.rounds)
    assert out.fold_psnr == [[30.0, 30.0]] * 2 and out.searches == []
    before, after = pose_errors(start, ds.c2w)[0].mean(), pose_errors(out.c2w, ds.c2w)[0].mean()
    assert float(after) < 0.2 * float(before)  # from ~3 deg
    kw = dict(pivot=torch.zeros(3), translation_scale=0.16)
    with pytest.raises(ValueError, match="folds must be between 2"):
        cross_fit_poses(Exact, ds, start, schedule=CrossFitSchedule(folds=1), **kw)
    with pytest.raises(ValueError, match="set by cross_fit_poses"):
        cross_fit_poses(Exact, ds, start, steps=3, **kw)
    with pytest.raises(ValueError, match=r"c2w must be \(6, 4, 4\)"):
        cross_fit_poses(Exact, ds, start[:2], **kw)
