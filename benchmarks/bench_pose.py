"""Benchmark of the pose-refinement plug-in (:mod:`codesign.pose`): BARF-style joint refinement of noisy cameras,
its coarse-to-fine ablation, identifiability and error floors, object-pose refinement and co-design on refined
poses, on views of the default procedural can.

One subcommand per part (``true``, ``joint``, ``noc2f``, ``ident``, ``codesign``; ``suite`` runs several with
their defaults, and is what runs without a subcommand). Options before the subcommand set the scene, the field
and the run; those after it are the part's own (``bench_pose.py joint --help``). Each part prints its summary
and writes ``pose_<part><suffix>.json`` into ``results/`` beside this script (git-ignored); ``--out`` also
collects every part into one file (what ``codesign bench pose`` reads).

What each part measures, the commands behind the README's figures and which figures have a committed result
file: ``benchmarks/README.md``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np
import torch

from codesign.data.frames import FrameCameras, make_frames
from codesign.data.procedural import make_can
from codesign.data.synth import ViewCameras, render_views
from codesign.data.types import Frame
from codesign.fields.grid import GridField, GridSpec
from codesign.fields.nerf_mlp import NerfEncoding, NerfLayers, NerfMLP
from codesign.geometry.align import pose_errors
from codesign.geometry.lie import se3_exp
from codesign.io import atomic_write_text
from codesign.optim.train import train_field, train_settings
from codesign.pose import (
    OBJECT_POSE_SCHEDULE,
    CoarseToFine,
    GridCoarseToFine,
    PhotometricSchedule,
    PoseRefiner,
    PoseWarmup,
    heldout_psnr,
    init_test_poses,
    pose_metrics,
    pose_metrics_modulo_spin,
    refine_object_pose,
    test_time_optimize,
)
from codesign.pose.evaluate import (
    aligned_errors,
    azimuth_difference_deg,
    elevation_groups,
    errors_by_elevation,
    errors_by_pinned,
    floor_errors,
    object_axis_error_deg,
    spin_errors_deg,
)
from codesign.pose.gauss_newton import LMSchedule, ResidualRays, levenberg_marquardt_poses, pose_information
from codesign.pose.recipes import CrossFitSchedule, FoldRefine, PolishSchedule, cross_fit_poses, polish_poses
from codesign.pose.spin import SpinGrid, search_spin
from codesign.pose.init import aim_at_silhouettes
from codesign.pose.joint import default_stages, train_joint

RESULTS = Path(__file__).resolve().parent / "results"


PARTS = ("true", "joint", "noc2f", "ident", "codesign")
SUITE = "true,joint,noc2f"  # what runs without a subcommand (``codesign bench pose``)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Benchmark of the pose-refinement plug-in (codesign.pose); benchmarks/README.md says what each "
                    "subcommand measures and lists the commands behind the README's figures.",
        epilog="Options before the subcommand: the scene, the field and the run; after it: that part's own "
               "(`bench_pose.py joint --help`). Without a subcommand: `suite`, i.e. the parts true, joint and noc2f "
               "with their defaults.")
    g = p.add_argument_group("scene (views of the default procedural can, or of --mesh)")
    g.add_argument("--mesh", default="procedural:can",
                   help="the object: a scene file's object.mesh entry (procedural:can, a mesh file, or "
                        "shared:assets/ycb/005_tomato_soup_can/textured.obj, the real YCB can, as scenes/ycb.toml)")
    g.add_argument("--views", type=int, default=24, help="training views")
    g.add_argument("--heldout", type=int, default=4, help="held-out views")
    g.add_argument("--res", type=int, default=64, help="image width = height (pixels)")
    g.add_argument("--distance", type=float, default=0.2, help="camera distance from the can (m)")
    g.add_argument("--supersample", type=int, default=1, help="render_views supersample (anti-aliased views)")
    g = p.add_argument_group("field and its training")
    g.add_argument("--field", choices=("grid", "scene", "mlp"), default="grid",
                   help="grid: a small GridField (--grid-*); scene: the pipeline's base field for these views "
                        "(codesign.pipeline.make_field: 8 levels up to the views' finest resolution, "
                        "--density-levels for density); mlp: NerfMLP (PE c2f)")
    g.add_argument("--density-levels", type=int, default=5, help="--field scene: grid levels feeding the density")
    g.add_argument("--grid-levels", type=int, default=6)
    g.add_argument("--grid-base", type=int, default=8)
    g.add_argument("--grid-finest", type=int, default=64)
    g.add_argument("--sh-degree", type=int, default=4, help="GridField view-dependence (SH degree)")
    g.add_argument("--width", type=int, default=64, help="NerfMLP width")
    g.add_argument("--layers", type=int, default=4, help="NerfMLP depth")
    g.add_argument("--steps", type=int, default=800, help="training steps of the field (joint: of joint training)")
    g.add_argument("--batch", type=int, default=1024, help="rays per step")
    g.add_argument("--samples", type=int, default=32, help="samples per ray")
    g.add_argument("--lr", type=float, default=0.0, help="field learning rate, decays 10x (0: 1e-2 grid, 2e-3 MLP)")
    g.add_argument("--mask-weight", type=float, default=1.0, help="weight of the opacity-vs-mask BCE")
    g.add_argument("--random-background", action="store_true",
                   help="train over random background colours (the base field's default, [train] random_background)")
    g.add_argument("--occupancy", action="store_true", help="train with the occupancy grid (skips empty samples)")
    g.add_argument("--pad", type=float, default=-1.0,
                   help="grow the field's box by this many metres per side (-1: 0.02 for joint/noc2f --recipe "
                        "staged, else 0); blurred targets need room for their halo, and so do the back-projected "
                        "silhouettes of noisy cameras (barf recipe, sigma 0.05: 6.2 deg unpadded vs 3.1 deg with 0.02)")
    g.add_argument("--c2f-start", type=float, default=0.1, help="coarse-to-fine window: opens at this fraction")
    g.add_argument("--c2f-end", type=float, default=0.5, help="coarse-to-fine window: fully open at this fraction")
    g = p.add_argument_group("run")
    g.add_argument("--suffix", default="", help="appended to the result file names (pose_<part><suffix>.json)")
    g.add_argument("--out", type=Path, default=None,
                   help="also write every part's results into this one JSON file (what `codesign bench` reads)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--threads", type=int, default=0, help="torch threads (0: leave torch's default)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    t = sub.add_parser("true", help="the field at the true poses (held-out PSNR reference, gradient check) and "
                                    "object-pose refinement in scene frames with it")
    t.add_argument("--obj-frames", type=int, default=4, help="scene frames")
    t.add_argument("--obj-res", type=int, default=128, help="scene frame size (pixels)")
    _object_noise(t)

    for name, what in (("joint", "joint field + pose training from noisy poses, BARF's coarse-to-fine window"),
                       ("noc2f", "the same without the coarse-to-fine window (ablation)")):
        _joint_options(sub.add_parser(name, help=what))

    i = sub.add_parser("ident", help="which cameras' poses the views pin (Cramer-Rao bound, spin margins, held-out "
                                     "residuals against fold fields); --floor: the error floor")
    i.add_argument("--fold-steps", type=int, default=2000, help="training steps of each fold's field")
    i.add_argument("--rays", type=int, default=4096, help="rays per view")
    i.add_argument("--lm-iterations", type=int, default=6, help="--floor: LM iterations")
    i.add_argument("--pinned-deg", type=float, default=1.0,
                   help="a camera counts as pinned when its rotation std (pose_information) is at most this (deg)")
    i.add_argument("--spin-span", type=float, default=20.0,
                   help="each camera's spin profile over +-this (deg, 1 deg steps) against its fold field, and its "
                        "margin (SpinSearchResult.margin); 0: skip")
    i.add_argument("--floor", action="store_true",
                   help="also refine every camera from its true pose against its fold field (spin search, then LM) "
                        "and report where it ends: the error floor of cross-fitted refinement")
    i.add_argument("--from", dest="ident_from", default="",
                   help="a joint/noc2f result JSON whose refined poses are scored too and split by the true field's "
                        "flags")

    c = sub.add_parser("codesign", help="co-design on the default scene with true, noisy and refined object poses")
    c.add_argument("--train-seconds", type=float, default=90.0, help="base-field training budget")
    c.add_argument("--optimize-steps", type=int, default=60, help="co-design steps per run")
    c.add_argument("--per-background", type=int, default=2, help="frames per background photo")
    _object_noise(c)

    s = sub.add_parser("suite", help="several parts in a row, each with its defaults")
    s.add_argument("--parts", default=SUITE, help=f"comma list of {', '.join(PARTS)}")
    return p


def _object_noise(p: argparse.ArgumentParser) -> None:
    p.add_argument("--obj-rot", type=float, default=5.0, help="object-pose rotation noise (deg, about a random axis)")
    p.add_argument("--obj-trans", type=float, default=0.01, help="object-pose translation noise (m, random direction)")
    p.add_argument("--obj-steps", type=int, default=300, help="object-pose refinement steps")


def _joint_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--noise", default="0.02,0.05,0.15",
                   help="comma list of BARF se(3) noise stds (rotation rad; translation scaled), one run each")
    p.add_argument("--recipe", choices=("barf", "staged"), default="barf",
                   help="barf: one run, BARF's window + warm-up; staged: codesign.pose.joint.train_joint with "
                        "default_stages (blurred targets + grid levels opening, --pose-lr as its start rate)")
    p.add_argument("--pose-lr", type=float, default=1e-3,
                   help="pose learning rate (BARF's 1e-3; translation in units of --distance)")
    p.add_argument("--pose-lr-end", type=float, default=1e-4, help="pose learning rate at the end (exponential)")
    p.add_argument("--warmup", type=float, default=0.2, help="barf recipe: fraction of training before the poses move")
    p.add_argument("--init", choices=("none", "silhouette"), default="none",
                   help="silhouette: aim each noisy camera at the masks' common centre first "
                        "(codesign.pose.init.aim_at_silhouettes), then refine")
    p.add_argument("--hold-orbit", type=int, default=0,
                   help="staged recipe: the first this many stages keep each camera's orbit (w_x, w_y) fixed")
    p.add_argument("--polish", type=int, default=0,
                   help="staged recipe, after joint training: this many Levenberg-Marquardt pose rounds against the "
                        "frozen field, with --polish-steps of field training at the new poses between them "
                        "(polish_poses)")
    p.add_argument("--polish-steps", type=int, default=400)
    p.add_argument("--polish-iterations", type=int, default=6, help="LM iterations per polish or cross-fit round")
    p.add_argument("--polish-rays", type=int, default=1024, help="rays per view in each LM round")
    p.add_argument("--cross-fit", type=int, default=0,
                   help="staged recipe, after joint training (and polish): this many cross-fitting rounds, each "
                        "camera refined by LM against fresh fields trained without its fold (cross_fit_poses); the "
                        "reported field is then trained afresh for --steps on all views at the final poses")
    p.add_argument("--folds", type=int, default=2, help="--cross-fit: number of camera folds")
    p.add_argument("--cross-fit-steps", type=int, default=2000, help="--cross-fit: training steps of each fold's field")
    p.add_argument("--cross-fit-rays", type=int, default=2048, help="--cross-fit: rays per view in each LM round")
    p.add_argument("--spin-rounds", type=int, default=0,
                   help="--cross-fit: in its first this many rounds, search each camera's spin about the can's axis "
                        "(+-25 deg, search_spin) before LM")
    p.add_argument("--tto-steps", type=int, default=100, help="test-time pose optimisation steps per held-out set")


def _args(argv=None) -> argparse.Namespace:
    """The command line; without a subcommand, ``suite`` with its defaults."""
    p = _parser()
    a = p.parse_args(argv)
    if a.command is None:
        a.command, a.parts = "suite", SUITE
    if a.command == "suite":
        bad = [x for x in _split(a.parts) if x not in PARTS]
        if bad:
            p.error(f"suite --parts: unknown part {bad[0]!r}; use {', '.join(PARTS)}")
    return a


def _split(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def _part_args(a: argparse.Namespace, part: str) -> argparse.Namespace:
    """The options a part runs with: ``a`` itself when it is that part's subcommand; under ``suite``, the common
    options of ``a`` with that part's defaults."""
    if a.command == part:
        return a
    p = _parser()
    common = vars(p.parse_args([]))  # the options before the subcommand (and command=None)
    return argparse.Namespace(**{**vars(p.parse_args([part])), **{k: getattr(a, k) for k in common}, "command": part})


def _scene(a):
    mesh = _load_object(a.mesh)
    cameras = ViewCameras(count=a.views + a.heldout, resolution=(a.res, a.res), distance=a.distance, seed=a.seed)
    ds = render_views(mesh, cameras=cameras, supersample=a.supersample)
    every = max(1, (a.views + a.heldout) // max(a.heldout, 1))
    test_idx = [i for i in range(len(ds)) if i % every == every - 1][: a.heldout]
    train_idx = [i for i in range(len(ds)) if i not in test_idx]
    return mesh, ds.subset(train_idx), ds.subset(test_idx)


def _noisy(c2w: torch.Tensor, a, noise: float) -> torch.Tensor:
    g = torch.Generator().manual_seed(a.seed + 1)
    n = c2w.shape[0]
    sig_t = noise * a.distance / 4.0
    xi = torch.cat([torch.randn(n, 3, generator=g) * sig_t, torch.randn(n, 3, generator=g) * noise], -1)
    return c2w @ se3_exp(xi.to(c2w.dtype))


def _field(ds, a, c2f: bool) -> tuple[torch.nn.Module, list]:
    """The field and its coarse-to-fine callback (none without c2f)."""
    torch.manual_seed(a.seed)
    if a.field == "scene":
        from codesign.pipeline import finest_resolution, make_field

        field = make_field("fast", ds.aabb, finest_resolution(ds, ds.aabb), density_levels=a.density_levels)
        return field, ([GridCoarseToFine(field, start=a.c2f_start, end=a.c2f_end)] if c2f else [])
    if a.field == "grid":
        field = GridField(aabb=ds.aabb, grid=GridSpec(n_levels=a.grid_levels, base_res=a.grid_base,
                                                       finest_res=a.grid_finest, log2_table_size=None),
                          sh_degree=a.sh_degree)
        return field, ([GridCoarseToFine(field, start=a.c2f_start, end=a.c2f_end)] if c2f else [])
    field = NerfMLP(aabb=ds.aabb, layers=NerfLayers(width=a.width, n_layers=a.layers,
                                                    skips=(a.layers // 2 - 1,) if a.layers > 2 else (),
                                                    feature_dim=a.width, color_width=a.width // 2),
                    encoding=NerfEncoding(c2f=c2f))
    return field, ([CoarseToFine(field, start=a.c2f_start, end=a.c2f_end)] if c2f else [])


def _centre(views) -> torch.Tensor:
    """The centre of the views' box (the can's centre, on its axis)."""
    return 0.5 * (views.aabb[0] + views.aabb[1])


def _load_object(spec: str):
    """The benchmark's object: the procedural can, or a mesh entry as a scene file gives it (``shared:...``)."""
    if spec == "procedural:can":
        return make_can()
    from codesign.config import resolve_path
    from codesign.data.procedural import load_mesh

    if spec.startswith("procedural:"):
        return load_mesh(spec)
    return load_mesh(str(resolve_path(spec, Path.cwd(), what="--mesh", from_cli=True)))


def _object_size(mesh) -> float:
    """The object's size: diagonal of the mesh's tight bounding box (0.14 m for the can)."""
    return float(np.linalg.norm(np.asarray(mesh.extents, dtype=np.float64)))


def _padded(ds, a):
    """The views with their box grown by ``--pad`` (the field is built on ``ds.aabb``)."""
    pad = a.pad if a.pad >= 0 else (0.02 if getattr(a, "recipe", None) == "staged" else 0.0)
    if pad == 0:
        return ds
    out = ds.subset(list(range(len(ds))))
    out.aabb = torch.stack([ds.aabb[0] - pad, ds.aabb[1] + pad])
    return out


def _train(ds, a, *, refiner=None, c2f=True, log=None):
    ds = _padded(ds, a)
    lr = a.lr if a.lr > 0 else (2e-3 if a.field == "mlp" else 1e-2)
    if refiner is not None and a.recipe == "staged":
        if a.field == "mlp":
            raise ValueError("bench_pose: --recipe staged needs a grid field (--field grid or scene)")
        field, _ = _field(ds, a, False)
        t0 = time.perf_counter()
        stages = default_stages(a.steps, pose_lr=a.pose_lr, field_lr=lr, hold_orbit=a.hold_orbit)
        kw = dict(batch_rays=a.batch, n_samples=a.samples, occupancy=a.occupancy, progress=False, seed=a.seed,
                  random_background=a.random_background)
        results = train_joint(field, ds, refiner, stages, c2f=c2f, callbacks=[log] if log is not None else [], **kw)
        res = results[-1]
        res.steps = sum(r.steps for r in results)
        poses = refiner.corrected_poses().detach()
        if a.polish > 0:
            if log is not None:
                log.rows.append(log.row(res.steps, res.psnr, poses, "joint"))
            rkw = _fixed_render_kw(res)
            schedule = PolishSchedule(rounds=a.polish, lm_iterations=a.polish_iterations, field_steps=a.polish_steps,
                                      rays_per_view=a.polish_rays, seed=a.seed)
            out = polish_poses(field, ds, poses, pivot=refiner.pivot, translation_scale=a.distance, render_kw=rkw,
                               schedule=schedule, **{k: v for k, v in kw.items() if k != "seed"})
            poses = out.c2w
            if log is not None:  # one row per LM round (its field refit's steps counted before it)
                for k, lm in enumerate(out.rounds):
                    log.rows.append(log.row(res.steps + k * a.polish_steps, None, lm.c2w, f"polish {k}",
                                            lm_losses=lm.losses, lm_accepted=lm.accepted))
        if a.cross_fit > 0:
            if log is not None and a.polish == 0:
                log.rows.append(log.row(res.steps, res.psnr, poses, "joint"))

            def _round(r, P):
                if log is not None:
                    log.rows.append(log.row(res.steps + a.polish * a.polish_steps + (r + 1) * a.folds * a.cross_fit_steps,
                                            None, P, f"cross-fit {r}"))

            out = cross_fit_poses(lambda: _field(ds, a, False)[0], ds, poses, pivot=refiner.pivot,
                                  translation_scale=a.distance,
                                  schedule=CrossFitSchedule(a.folds, a.cross_fit, a.cross_fit_steps, lr, a.seed, _round),
                                  refine=FoldRefine(a.polish_iterations, a.cross_fit_rays,
                                                    (0.0, 0.0, 1.0) if a.spin_rounds > 0 else None, a.spin_rounds),
                                  **{k: v for k, v in kw.items() if k != "seed"})
            poses = out.c2w
            # The reported field: trained afresh on every view at the final poses, as the reference is.
            ds_final = ds.subset(list(range(len(ds))))
            ds_final.c2w = poses.to(ds.c2w.dtype)
            field, _ = _field(ds, a, False)
            res = train_field(field, ds_final, **train_settings(steps=a.steps, lr=lr, mask_loss_weight=a.mask_weight, **kw))
        return field, res, time.perf_counter() - t0, poses
    field, cbs = _field(ds, a, c2f)
    kw = {}
    if refiner is not None:
        group = refiner.param_group(a.pose_lr, lr_decay=a.pose_lr_end / a.pose_lr)
        kw = dict(ray_transform=refiner, extra_param_groups=[group])
        cbs = cbs + [PoseWarmup(refiner, until=a.warmup)]
    if log is not None:
        cbs = cbs + [log]
    t0 = time.perf_counter()
    res = train_field(field, ds, **train_settings(steps=a.steps, batch_rays=a.batch, n_samples=a.samples, lr=lr,
                                                  callbacks=cbs, mask_loss_weight=a.mask_weight, occupancy=a.occupancy,
                                                  progress=False, seed=a.seed, random_background=a.random_background,
                                                  **kw))
    poses = refiner.corrected_poses().detach() if refiner is not None else None
    return field, res, time.perf_counter() - t0, poses


class _PoseLog:
    """Callback: pose errors (after alignment) every ``every`` steps, for the curve in the JSON."""

    def __init__(self, refiner, true_c2w, size, every: int = 100) -> None:
        self.refiner, self.true, self.size, self.every, self.rows = refiner, true_c2w, size, every, []

    def row(self, step, psnr, poses, phase: str, **extra) -> dict:
        out = {"step": step, "psnr_batch": psnr, "phase": phase, **extra}
        if poses is not None:
            m = pose_metrics(poses, self.true, object_size=self.size)
            out.update(rot_mean_deg=m.rot_mean_deg, trans_mean=m.trans_mean)
        return out

    def on_step(self, s) -> None:
        if s.step % self.every == 0:
            self.rows.append(self.row(s.step, s.psnr, self.refiner.corrected_poses().detach(), "joint"))


def _render_kw(res) -> dict:
    kw = dict(res.render_kwargs)
    kw.pop("ndc", None)
    return kw


def _fixed_render_kw(res) -> dict:
    """The render settings a frozen field is scored with by the pose steps (LM, search, information, TTO)."""
    return {k: v for k, v in _render_kw(res).items() if k in ("near", "far", "aabb", "n_samples")}


def _gradient_check(field, train, a, views=(0, 5, 10), noise: float = 0.02, eps: float = 1e-4) -> dict:
    """Autograd vs central finite differences of the photometric + mask loss w.r.t. the pose twists, through the
    real rendering of the trained field (float64, fixed stratified bins), on a few views at small noise."""
    from codesign.geometry.camera import pixel_rays
    from codesign.render.renderer import RenderSettings, render_rays

    views = [v for v in views if v < len(train)]
    f64 = copy.deepcopy(field).double().requires_grad_(False)
    start = _noisy(train.c2w, a, noise)[views].double()
    centre = (0.5 * (train.aabb[0] + train.aabb[1])).double()
    ref = PoseRefiner(len(views), mode="camera", poses=start, pivot=centre, translation_scale=a.distance).double()
    rays = [pixel_rays(train.intrinsics[v], start[j]) for j, v in enumerate(views)]
    o = torch.cat([r[0].reshape(-1, 3) for r in rays])
    d = torch.cat([r[1].reshape(-1, 3) for r in rays])
    idx = torch.arange(len(views)).repeat_interleave(rays[0][0].reshape(-1, 3).shape[0])
    rgb = train.images[views].reshape(-1, 3).double()
    mask = train.masks[views].reshape(-1).double()
    kw = dict(near=0.0, far=10.0, aabb=train.aabb.double(), n_samples=64, early_stop_eps=0.0,
              background=torch.zeros(3, dtype=torch.float64))

    def loss():
        oo, dd = ref(idx, o, d)
        out = render_rays(oo, dd, f64, RenderSettings(**kw))
        return ((out["rgb"] - rgb) ** 2).mean() + a.mask_weight * ((out["opacity"] - mask) ** 2).mean()

    loss().backward()
    fd = torch.zeros_like(ref.delta)
    with torch.no_grad():
        for i in range(len(views)):
            for k in range(6):
                ref.delta[i, k] += eps
                up = loss()
                ref.delta[i, k] -= 2 * eps
                down = loss()
                ref.delta[i, k] += eps
                fd[i, k] = (up - down) / (2 * eps)
    g = ref.delta.grad
    cos = torch.nn.functional.cosine_similarity(g, fd, dim=1)
    return {"views": list(views), "noise": noise, "cosine_per_view": [float(c) for c in cos],
            "autograd": g.tolist(), "finite_difference": fd.tolist()}


def part_true(a, mesh, train, test) -> dict:
    field, res, secs, _ = _train(train, a)
    kw = _render_kw(res)
    psnr = heldout_psnr(field, test, test.c2w, render_kw=kw)
    out = {"part": "true", "field": a.field, "train_seconds": secs, "steps": res.steps,
           "train_psnr_last_batch": res.psnr, "heldout_psnr_mean": sum(psnr) / len(psnr), "heldout_psnr": psnr,
           "gradient_check": _gradient_check(field, train, a)}
    # Object-pose refinement in scene frames, with the field trained on true poses.
    frames = make_frames(mesh, train_backgrounds=["skimage:coffee", "skimage:chelsea"], heldout_backgrounds=[],
                         per_background=max(1, (a.obj_frames + 1) // 2),
                         cameras=FrameCameras(resolution=(a.obj_res, a.obj_res), distance=(0.3, 0.4)),
                         seed=a.seed).train[: a.obj_frames]
    g = torch.Generator().manual_seed(a.seed + 7)
    rows = []
    centre = 0.5 * (train.aabb[0] + train.aabb[1])
    t0 = time.perf_counter()
    for f in frames:
        axis = torch.nn.functional.normalize(torch.randn(3, generator=g), dim=0)
        shift = torch.nn.functional.normalize(torch.randn(3, generator=g), dim=0) * a.obj_trans
        # Noise about the object's centre (in object axes): turn by obj_rot deg, shift by obj_trans m.
        xi = torch.cat([shift, axis * math.radians(a.obj_rot)])
        E = se3_exp(xi)
        P = torch.eye(4)
        P[:3, 3] = centre
        start = f.obj2cam @ P @ E @ torch.linalg.inv(P)
        noisy = Frame(background=f.background, K=f.K, obj2cam=start, mask=f.mask, image=f.image, name=f.name)
        refined = refine_object_pose(field, noisy, schedule=replace(OBJECT_POSE_SCHEDULE, steps=a.obj_steps),
                                     aabb=train.aabb, n_samples=a.samples)
        row = {"frame": f.name}
        for tag, T in (("before", start), ("after", refined)):
            r, t = pose_errors(T[None].double(), f.obj2cam[None].double())
            row.update({f"rot_deg_{tag}": float(r), f"trans_m_{tag}": float(t),
                        f"axis_deg_{tag}": object_axis_error_deg(T, f.obj2cam)})
        rows.append(row)
    mean = lambda k: sum(r[k] for r in rows) / len(rows)  # noqa: E731
    out["object_pose"] = {
        "frames": len(frames), "frame_res": a.obj_res, "noise_deg": a.obj_rot, "noise_m": a.obj_trans,
        "steps": a.obj_steps, "per_frame": rows,
        "rot_deg_after_mean": mean("rot_deg_after"), "trans_m_after_mean": mean("trans_m_after"),
        "axis_deg_after_mean": mean("axis_deg_after"), "axis_deg_before_mean": mean("axis_deg_before"),
        "seconds": time.perf_counter() - t0,
    }
    return out


def _information(field, views, c2w: torch.Tensor, res, a):
    """:func:`pose_information` of ``views`` at ``c2w`` with ``field`` (the render settings it was trained with)."""
    rkw = _fixed_render_kw(res)
    centre = 0.5 * (views.aabb[0] + views.aabb[1])
    return pose_information(field, views, c2w, pivot=centre, translation_scale=a.distance, render_kw=rkw,
                            rays=ResidualRays(per_view=a.rays, mask_weight=a.mask_weight))


class _FoldScores(NamedTuple):
    """What :func:`_fold_information` measures per camera (``None`` where not asked for)."""

    std: torch.Tensor  # (N,) rotation std (deg) along the least-pinned axis
    axis: torch.Tensor  # (N, 3) that axis
    noise: torch.Tensor  # (N,) held-out residual variance at the poses scored
    other: torch.Tensor | None  # (N,) residual variance at ``score_at``
    margin: torch.Tensor | None  # (N,) spin margin
    best_turn: torch.Tensor | None  # (N,) best turn of the spin profile (deg)
    settled: torch.Tensor | None  # (N, 4, 4) the poses refined from the ones scored (``floor``)


def _fold_information(views, c2w: torch.Tensor, a, score_at: torch.Tensor | None = None,
                      floor: bool = False) -> _FoldScores:
    """Per camera the rotation std (deg), weakest axis and residual variance from :func:`pose_information` against
    a field trained (``--fold-steps``) on the other of two interleaved folds at ``c2w``: a field trained on
    a camera has memorised it at its pose, so its bound measures that memory, not what the image pins.

    ``score_at``: another (N, 4, 4) pose set in the same frame; the same fields then also give each camera's
    residual variance at those poses (``other``). With ``--spin-span``, ``margin`` and ``best_turn`` are
    each camera's spin margin and best turn from :func:`~codesign.pose.spin.search_spin` at ``c2w``.
    ``floor``: ``settled`` is every camera refined from ``c2w`` against its fold field (turned to its best spin
    when the profile was taken, then ``--lm-iterations`` of LM on ``--rays`` rays): where pose
    refinement ends when it starts at ``c2w`` with a field that has not seen the camera."""
    n = len(views)
    f64 = dict(dtype=torch.float64)
    std, axis, noise = torch.empty(n, **f64), torch.empty(n, 3, **f64), torch.empty(n, **f64)
    other = None if score_at is None else torch.empty(n, **f64)
    margin = best_turn = None
    if a.spin_span > 0:
        margin, best_turn = torch.empty(n, **f64), torch.empty(n, **f64)
    settled = c2w.double().clone() if floor else None
    pivot = 0.5 * (views.aabb[0] + views.aabb[1])
    lr = a.lr if a.lr > 0 else 1e-2
    rays = ResidualRays(per_view=a.rays, mask_weight=a.mask_weight)
    for k in range(2):
        held = list(range(k, n, 2))
        seen = [i for i in range(n) if i % 2 != k]
        ds = _padded(views.subset(seen), a)
        ds.c2w = c2w[seen].to(views.c2w.dtype)
        field, _ = _field(ds, a, False)
        res = train_field(field, ds, **train_settings(steps=a.fold_steps, lr=lr, mask_loss_weight=a.mask_weight,
                                                      batch_rays=a.batch, n_samples=a.samples, occupancy=a.occupancy,
                                                      random_background=a.random_background, seed=a.seed + k,
                                                      progress=False))
        held_views, start, rkw = views.subset(held), c2w[held].to(views.c2w.dtype), _fixed_render_kw(res)
        info = _information(field, held_views, start, res, a)
        std[held] = info.rotation_std_deg()
        axis[held] = info.weakest_rotation_axis(c2w[held].double())
        noise[held] = info.noise
        if other is not None:
            other[held] = _information(field, held_views, score_at[held].to(views.c2w.dtype), res, a).noise
        if margin is not None:
            spin = search_spin(field, held_views, start, pivot=pivot, render_kw=rkw,
                               grid=SpinGrid(span_deg=a.spin_span, step_deg=1.0, min_gain=0.0), rays=rays)
            margin[held], best_turn[held] = spin.margin(), spin.offsets_deg[spin.losses.argmin(-1)]
            start = spin.c2w
        if settled is not None:
            lm = levenberg_marquardt_poses(field, held_views, start, pivot=pivot, translation_scale=a.distance,
                                           render_kw=rkw, schedule=LMSchedule(iterations=a.lm_iterations),
                                           rays=replace(rays, seed=a.seed + k))
            settled[held] = lm.c2w.double()
    return _FoldScores(std, axis, noise, other, margin, best_turn, settled)


def _spin_profile(margin: torch.Tensor, turn: torch.Tensor, views) -> dict:
    """Per camera the spin margin and the best turn (deg) of its profile, and their summaries below / above 55 deg
    elevation (median margin, mean |best turn|: the turn away from the poses scored that the field prefers)."""
    out = {"margin": [round(float(x), 4) for x in margin], "best_turn_deg": [float(x) for x in turn]}
    for name, sel in elevation_groups(views.c2w, _centre(views)).items():
        if sel.any():
            out[name] = {"margin_median": float(margin[sel].median()), "margin_q10": float(margin[sel].quantile(0.1)),
                         "best_turn_abs_mean_deg": float(turn[sel].abs().mean())}
    return out


def _floor(settled: torch.Tensor, views, size: float) -> dict:
    """:func:`~codesign.pose.evaluate.floor_errors` of the cameras refined from their true poses
    (:func:`_fold_information` ``floor``), with each camera's rotation and spin error (deg)."""
    centre = _centre(views)
    out = floor_errors(settled, views.c2w, centre, size)
    rot, _ = pose_errors(settled.double(), views.c2w.double())
    out["rot_deg"] = [round(float(x), 4) for x in rot]
    out["spin_deg"] = [round(float(x), 4) for x in azimuth_difference_deg(settled, views.c2w, centre)]
    return out


def _residual_table(fields_true: tuple, fields_refined: tuple, views) -> dict:
    """Mean held-out residual variance of the cameras below / above 55 deg elevation (and all), for fold fields
    trained at the true and at the refined poses, each scoring the cameras at both pose sets. ``fields_*``:
    (at true poses, at refined poses) per-camera variances from :func:`_fold_information`."""
    groups = {**elevation_groups(views.c2w, _centre(views)), "all": torch.ones(len(views), dtype=torch.bool)}

    def row(v):
        return {g: float(v[sel].mean()) for g, sel in groups.items() if sel.any()}

    return {"fields_at_true_poses": {"cameras_at_true": row(fields_true[0]), "cameras_at_refined": row(fields_true[1])},
            "fields_at_refined_poses": {"cameras_at_true": row(fields_refined[1]),
                                        "cameras_at_refined": row(fields_refined[0])}}


def _identifiability(std: torch.Tensor, axis: torch.Tensor, noise: torch.Tensor, views) -> dict:
    """Summary of :func:`_fold_information`: rotation std per camera (deg), its quantiles below / above 55 deg
    elevation, the weakest axis' z component (1: the can's axis), and the held-out residual variance."""
    below, above = elevation_groups(views.c2w, _centre(views)).values()
    q = lambda x: {f"q{int(p * 100)}": float(x.quantile(p)) for p in (0.1, 0.5, 0.9)}  # noqa: E731
    return {"rotation_std_deg": [round(float(x), 4) for x in std], "weakest_axis_z": [round(float(x), 3) for x in axis[:, 2].abs()],
            "std_deg_below_55": q(std[below]), "std_deg_above_55": q(std[above]),
            "weakest_axis_z_median": float(axis[:, 2].abs().median()),
            "heldout_residual_variance_mean": float(noise.mean())}


def part_ident(a, mesh, train, test) -> dict:
    """Which cameras' poses the default views pin: :func:`pose_information` of each camera against a field
    trained on the other half of the cameras (true poses), at its true pose. With ``--from`` the same at
    that result's refined poses (aligned to the true ones first), the refined errors split by the true-pose
    flags, and ``heldout_residual``: every fold field (trained at the true or at the refined poses) scores its
    held-out cameras at both pose sets, per elevation group. Where the refined fields at the refined poses
    score as low as the true fields at the true poses, the images do not tell the two configurations apart."""
    from codesign.geometry.align import align_cameras

    t0 = time.perf_counter()
    est = None
    if a.ident_from:
        run = json.loads(Path(a.ident_from).read_text())["runs"][0]
        rows = torch.tensor(run["refined_c2w"], dtype=torch.float64).reshape(-1, 3, 4)
        if rows.shape[0] != len(train):
            raise SystemExit(f"bench_pose: {a.ident_from} has {rows.shape[0]} cameras, the scene {len(train)}")
        est = torch.eye(4, dtype=torch.float64).repeat(len(rows), 1, 1)
        est[:, :3] = rows
        est, _ = align_cameras(est, train.c2w.double())  # into the true frame: both pose sets meet one field
    size = _object_size(mesh)
    t = _fold_information(train, train.c2w, a, score_at=est, floor=a.floor)
    out = {"part": "ident", "true_poses": _identifiability(t.std, t.axis, t.noise, train)}
    out["true_poses"]["pinned_count"] = int((t.std <= a.pinned_deg).sum())
    if t.margin is not None:
        out["true_poses"]["spin"] = _spin_profile(t.margin, t.best_turn, train)
    if t.settled is not None:
        out["floor"] = _floor(t.settled, train, size)
    if est is not None:
        r = _fold_information(train, est, a, score_at=train.c2w.double())
        out["from"] = a.ident_from
        out["refined_poses"] = _identifiability(r.std, r.axis, r.noise, train)
        out["refined_split_by_true_field"] = errors_by_pinned(t.std, est, train.c2w, size, a.pinned_deg)
        out["heldout_residual"] = _residual_table((t.noise, t.other), (r.noise, r.other), train)
        if r.margin is not None:
            from scipy.stats import spearmanr

            out["refined_poses"]["spin"] = _spin_profile(r.margin, r.best_turn, train)
            rot, _ = aligned_errors(est, train.c2w)
            out["refined_poses"]["spin"]["spearman_margin_vs_rot_error"] = float(
                spearmanr(r.margin.numpy(), rot.numpy())[0])
    out["seconds"] = time.perf_counter() - t0
    return out


def part_joint(a, mesh, train, test, *, c2f: bool, noise: float) -> dict:
    noisy = _noisy(train.c2w, a, noise)
    ds = train.subset(list(range(len(train))))
    ds.c2w = noisy
    size = _object_size(mesh)
    centre = 0.5 * (train.aabb[0] + train.aabb[1])
    before = pose_metrics(noisy, train.c2w, object_size=size)
    before_spin = pose_metrics_modulo_spin(noisy, train.c2w, object_size=size, centre=centre)
    aimed = {}
    if a.init == "silhouette":
        aim = aim_at_silhouettes(noisy, train.masks, train.intrinsics, point=centre)
        noisy = aim.c2w
        ds.c2w = noisy
        aimed = {"after_init": pose_metrics(noisy, train.c2w, object_size=size).as_dict(),
                "after_init_modulo_spin": pose_metrics_modulo_spin(noisy, train.c2w, object_size=size,
                                                                   centre=centre).as_dict()}
    refiner = PoseRefiner(len(ds), mode="camera", poses=noisy, pivot=centre, translation_scale=a.distance)
    log = _PoseLog(refiner, train.c2w, size)
    field, res, secs, refined = _train(ds, a, refiner=refiner, c2f=c2f, log=log)
    after = pose_metrics(refined, train.c2w, object_size=size)
    after_spin = pose_metrics_modulo_spin(refined, train.c2w, object_size=size, centre=centre)
    s0, s1 = spin_errors_deg(noisy, train.c2w, centre), spin_errors_deg(refined, train.c2w, centre)
    spin = {"spin_std_deg_start": float(s0.std()), "spin_std_deg_after": float(s1.std()),
            "spin_corr_start_after": float(torch.corrcoef(torch.stack([s0, s1]))[0, 1]),
            "after_by_elevation": errors_by_elevation(refined, train.c2w, centre, size)}
    kw = _render_kw(res)
    init = init_test_poses(refined, train.c2w, test.c2w)
    psnr_init = heldout_psnr(field, test, init, render_kw=kw)
    tto_kw = _fixed_render_kw(res)
    opt = test_time_optimize(field, test, init, schedule=PhotometricSchedule(steps=a.tto_steps, lr=1e-3, lr_end=1e-4,
                                                                             seed=a.seed),
                             render_kw=tto_kw, pivot=centre, translation_scale=a.distance)
    psnr = heldout_psnr(field, test, opt, render_kw=kw)
    return {
        "part": "joint" if c2f else "noc2f", "c2f": c2f, "field": a.field, "train_seconds": secs, "steps": res.steps,
        "object_size_m": size, "noise": noise, "noise_trans_m": noise * a.distance / 4.0,
        "before": before.as_dict(), "after": after.as_dict(),
        "before_modulo_spin": before_spin.as_dict(), "init": a.init, **aimed, "after_modulo_spin": after_spin.as_dict(), **spin, "curve": log.rows,
        "train_psnr_last_batch": res.psnr,
        "heldout_psnr_at_aligned_init_mean": sum(psnr_init) / len(psnr_init),
        "heldout_psnr_mean": sum(psnr) / len(psnr), "heldout_psnr": psnr,
        "refined_c2w": [[round(float(x), 6) for x in T[:3].reshape(-1)] for T in refined],  # 3x4 rows, for re-analysis
    }


def _perturb_object_pose(f: Frame, centre: torch.Tensor, a, g: torch.Generator) -> Frame:
    """The frame with its object pose turned by ``a.obj_rot`` deg about a random axis through ``centre`` (object
    axes) and shifted by ``a.obj_trans`` m in a random direction; image, mask and background unchanged."""
    axis = torch.nn.functional.normalize(torch.randn(3, generator=g), dim=0)
    shift = torch.nn.functional.normalize(torch.randn(3, generator=g), dim=0) * a.obj_trans
    P = torch.eye(4)
    P[:3, 3] = centre
    T = f.obj2cam @ P @ se3_exp(torch.cat([shift, axis * math.radians(a.obj_rot)])) @ torch.linalg.inv(P)
    return Frame(background=f.background, K=f.K, obj2cam=T, mask=f.mask, image=f.image, name=f.name)


def part_codesign(a) -> dict:
    """Co-design on the default scene's optimisation frames with true, noisy (``--obj-rot`` / ``--obj-trans``) and
    refined object poses; every run is scored on the same held-out frames (true poses)."""
    from codesign import pipeline
    from codesign.config import DEFAULT_SCENE
    from codesign.fields.perturbation import PerturbedField
    from codesign.pose import refine_frame_poses

    ov = {"train": {"max_seconds": a.train_seconds}, "optimize": {"steps": a.optimize_steps},
          "frames": {"per_background": a.per_background}, "scene": {"seed": a.seed}}
    scene = pipeline.load_scene(DEFAULT_SCENE, ov)
    estimator = pipeline.load_scene_estimator(scene)
    t0 = time.perf_counter()
    base, base_metrics = pipeline.train_base(scene, None, quiet=True)
    aabb = base.field.aabb
    frames = pipeline.build_frames(scene)
    centre = 0.5 * (aabb[0] + aabb[1])
    g = torch.Generator().manual_seed(a.seed + 11)
    noisy = [_perturb_object_pose(f, centre, a, g) for f in frames.train]
    t1 = time.perf_counter()
    refined, _ = refine_frame_poses(base.field, noisy, aabb=aabb,
                                    schedule=replace(OBJECT_POSE_SCHEDULE, steps=a.obj_steps, seed=a.seed))
    refine_s = time.perf_counter() - t1

    def errors(fs):
        r, t = zip(*[(float(x), float(y)) for f, true in zip(fs, frames.train)
                     for x, y in [pose_errors(f.obj2cam[None].double(), true.obj2cam[None].double())]])
        return {"rot_deg_mean": sum(r) / len(r), "trans_m_mean": sum(t) / len(t)}

    _, before = pipeline.heldout_scores(scene, base, aabb, frames.heldout, estimator)
    out = {"part": "codesign", "base_heldout_psnr": base_metrics["base.heldout.psnr"],
           "base_seconds": t1 - t0, "refine_seconds": refine_s, "train_frames": len(frames.train),
           "heldout_frames": len(frames.heldout), "heldout_iou_before": float(before["iou"].mean()),
           "pose_noisy": errors(noisy), "pose_refined": errors(refined)}
    for tag, fs in (("true_poses", frames.train), ("noisy_poses", noisy), ("refined_poses", refined)):
        t2 = time.perf_counter()
        pert, _, _ = pipeline.optimise_perturbation(scene, base, aabb, fs, estimator, quiet=True)
        _, after = pipeline.heldout_scores(scene, base, aabb, frames.heldout, estimator, PerturbedField(base.field, pert))
        out[tag] = {"heldout_iou_after": float(after["iou"].mean()),
                    "heldout_mean_prob_after": float(after["mean_prob"].mean()),
                    "seconds": time.perf_counter() - t2}
    return out


def _summary(out: dict) -> dict:
    """What is printed: everything but the arguments, per-step curves and per-frame rows."""
    drop = ("args", "curve", "per_frame", "refined_c2w", "rotation_std_deg", "weakest_axis_z", "margin", "best_turn_deg",
            "rot_deg", "spin_deg")
    clean = lambda d: {k: (clean(v) if isinstance(v, dict) else v) for k, v in d.items() if k not in drop}  # noqa: E731
    res = clean(out)
    if "runs" in out:
        res["runs"] = [clean(r) for r in out["runs"]]
    return res


def _run_part(part: str, a: argparse.Namespace, scene) -> dict:
    if part == "codesign":
        return part_codesign(a)
    mesh, train, test = scene()
    if part == "true":
        return part_true(a, mesh, train, test)
    if part == "ident":
        return part_ident(a, mesh, train, test)
    runs = [part_joint(a, mesh, train, test, c2f=part == "joint", noise=n) for n in (float(x) for x in _split(a.noise))]
    return {"part": part, "runs": runs}


def main(argv=None) -> int:
    a = _args(argv)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    RESULTS.mkdir(parents=True, exist_ok=True)
    parts = _split(a.parts) if a.command == "suite" else [a.command]
    views: list = []

    def scene():  # the views, rendered once for every part that needs them
        if not views:
            mesh, train, test = _scene(a)
            print(f"scene: {len(train)} train + {len(test)} held-out views at {a.res}px, object size "
                  f"{_object_size(mesh):.4f} m; steps {a.steps}, batch {a.batch}, samples {a.samples}", flush=True)
            views.extend((mesh, train, test))
        return views

    collected: dict[str, dict] = {}
    for part in parts:
        pa = _part_args(a, part)
        out = _run_part(part, pa, scene)
        out["args"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(pa).items()}
        atomic_write_text(RESULTS / f"pose_{part}{a.suffix}.json", json.dumps(out, indent=2))
        print(json.dumps(_summary(out), indent=2), flush=True)
        collected[part] = out
        if a.out is not None:
            from codesign.bench import git_commit, machine_info

            head = {"benchmark": "pose", "command": "python benchmarks/bench_pose.py " + " ".join(sys.argv[1:]),
                    "commit": git_commit(), "machine_info": machine_info()}
            atomic_write_text(a.out, json.dumps({**head, "parts": collected}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
