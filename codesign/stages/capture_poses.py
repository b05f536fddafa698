"""Pose refinement of a capture's cameras as an option of ``codesign train DATASET`` (``--refine-poses``).

Two parts around the base stage (:mod:`codesign.stages.base`):

* :class:`CapturePosesStage` (before it): joint field + pose training of the training views
  (:func:`codesign.pose.joint.train_joint` with one of the two recipes below) from the poses the capture gives.
  Its result is the dataset with the refined training poses, put back in the capture's own frame (the images fix the
  cameras only up to a similarity of the whole set, along which joint training drifts: the similarity that best
  maps the refined centres onto the given ones is applied), and the held-out views at their given poses. The base
  field is then trained at those poses, in the frame of the capture's box, as any other run.
* :func:`finish_capture_poses` (after it): each held-out view's pose optimised against the frozen base field
  (:func:`codesign.pose.evaluate.test_time_optimize`) and the held-out scores there, beside the scores at the
  given poses; each camera's confidence (:func:`codesign.pose.gauss_newton.pose_information`: the Cramer-Rao
  spread of its rotation and translation given the field, and its residual against the field); the poses written
  in the input's format next to the checkpoint (``checkpoints/transforms.json``: the input's keys, the refined
  ``transform_matrix`` of every frame, file paths made absolute so it loads from there) and the confidence
  (``checkpoints/pose_confidence.json``); one warning line naming the cameras whose pose the images leave open.

Two recipes (``train.refine_poses_recipe``). ``sharp``, the default, for poses within a few pixels as structure
from motion gives them: the field fits the given poses for the first half of the steps, then the poses move at
3e-4 on the sharp images. ``staged`` for poses degrees off: BARF-style coarse to fine, the blurred stages of
:func:`~codesign.pose.joint.default_stages`. On a 40-view capture of the default can at 128 px
(``benchmarks/bench_refine_exact.py``), ``sharp`` moves exact poses by 0.027-0.030 deg on average in 300 steps
(max 0.05-0.06; ``benchmarks/figures/refine_sharp_exact.json``) and 0.068 deg in 1500
(``refine_sharp_exact_1500.json``), where ``staged`` moved them 0.9-1.1 deg in 300
(``refine_exact_lr1e-3.json``); but from cameras turned 3.27 deg it gets only to 3.20 (300 steps) and 3.01 deg
(1500; ``refine_sharp_noise2*.json``), where ``staged`` got to 2.9 deg in 300 (``refine_noise2_lr1e-3.json``).
``sharp``'s moves are set by its learning-rate budget (about 0.1 deg per axis), not by how far a camera is off:
cameras 0.49 deg off end 0.45 deg off (``refine_sharp_budget_s20.json``).
A training camera turned 10 deg about its own axis is named poorly explained rather than corrected (tested
on 12 views at 32 px); one orbited 10 deg about the object, whose image changes far less, is not.

Metrics: ``pose.refined``, ``pose.mean_correction_deg``, ``pose.mean_correction_m`` (training cameras: the
rotation angle and centre shift between given and refined pose, in the capture's units), ``pose.max_correction_deg``,
``pose.frame_drift_deg`` / ``pose.frame_drift_scale`` (the drift taken out: its rotation angle and scale),
``pose.steps``, ``pose.open_cameras``, ``pose.poorly_explained_cameras``, ``pose.test_time_steps``,
``heldout.psnr_test_time_pose``, ``heldout.psnr_full_test_time_pose``, ``heldout.ssim_test_time_pose``,
``timing.pose_s``, ``timing.test_time_pose_s``.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from codesign.data.types import ViewDataset
from codesign.errors import InputError
from codesign.io import atomic_write_json, load_checkpoint, save_checkpoint
from codesign.progress import say
from codesign.runfolder import RunFolder, jsonable
from codesign.scene import Scene
from codesign.stages import Stage

__all__ = ["CapturePosesStage", "check_refinable", "finish_capture_poses", "write_refined_transforms",
           "OPEN_PIXELS", "POOR_RESIDUAL_FACTOR", "TEST_TIME_STEPS"]

OPEN_PIXELS = 1.0
"""A camera whose pose the images leave open: the standard deviation of its rotation along its least-pinned axis
(:meth:`PoseInformation.rotation_std_deg`) is above the angle of this many of its pixels, or that of its centre
along its least-pinned direction is above the width this many pixels cover at the scene's centre."""
POOR_RESIDUAL_FACTOR = 4.0
"""A camera whose residual variance against the base field at its refined pose exceeds this many times the median
of its split's cameras (training or held-out) is poorly explained by the field there (its pose, or its image, may
still be wrong)."""
BLUR_REFERENCE_PX = 64.0
"""Image width at which :func:`~codesign.pose.joint.default_stages`' blur was measured; narrower images get it
scaled down in proportion."""
SHARP_STEPS, STAGED_STEPS = 300, 1500
"""``train.refine_poses_steps`` 0 means these (config docs; :func:`~codesign.pose.joint.sharp_stages`' default)."""
SHARP_POSE_LR = 3e-4
"""``train.refine_poses_lr`` 0 means this for the ``sharp`` recipe (config docs)."""
STAGED_POSE_LR = 1e-3
"""... and this for the ``staged`` one."""
TEST_TIME_STEPS = 150
"""Adam steps of each held-out view's test-time pose optimisation (lr 1e-3 decaying to 1e-4, 1024 rays)."""


def check_refinable(ds: ViewDataset | None, source: Path, field: str) -> None:
    """One-line :class:`InputError` unless ``--refine-poses`` can run on this input."""
    if ds is None:
        raise InputError(f"--refine-poses refines a capture's camera poses; {source} is a scene file, whose views are "
                         "rendered at exact poses: give a transforms.json dataset (codesign synth writes one)")
    if ds.ndc:
        raise InputError(f"--refine-poses does not support LLFF folders (NDC rays) yet: give {source} as a "
                         "transforms.json (photos2dataset writes one beside poses_bounds.npy)")
    if field != "fast":
        raise InputError(f"--refine-poses trains with the grid's coarse-to-fine window and needs the fast field; "
                         f"got --field {field}: drop --field or give --field fast")


def _pivot_and_scale(views: ViewDataset) -> tuple[Tensor, float]:
    """The scene box's centre (the corrections' pivot) and the cameras' mean distance to it (metres per unit of
    the twists' translation, :class:`~codesign.pose.refine.PoseRefiner`)."""
    centre = (0.5 * (views.aabb[0] + views.aabb[1])).to(torch.float32)
    dist = float((views.c2w[:, :3, 3] - centre).norm(dim=-1).mean())
    return centre, max(dist, 1e-6)


def _corrections(given: Tensor, refined: Tensor) -> tuple[Tensor, Tensor]:
    """(N,) rotation angle (deg) and centre shift (the poses' units) from ``given`` to ``refined`` (N, 4, 4)."""
    from codesign.geometry.align import pose_errors

    return pose_errors(refined.detach().double(), given.detach().double())


@dataclass
class CapturePosesStage(Stage):
    """Joint field + pose training on the capture's training views; the result is the dataset at the refined
    training poses (held-out views at their given poses carried into the refined frame)."""

    name = "capture_poses"
    outputs = ("checkpoints/capture_poses.pt",)

    scene: Scene
    views: ViewDataset
    quiet: bool = False

    def compute(self, run: RunFolder) -> tuple[ViewDataset, dict[str, Any]]:
        from codesign.base_field import (finest_resolution, make_field, resolve_scene_model, split_indices,
                                         views_as_modelled, whole_scene_resolution)
        from codesign.geometry.align import align_cameras, rotation_error_deg
        from codesign.pose.joint import default_stages, sharp_stages, train_joint
        from codesign.pose.refine import PoseRefiner

        cfg, tc = self.scene.cfg, self.scene.cfg.train
        t0 = time.perf_counter()
        model = resolve_scene_model(tc.scene_model, self.views)
        views = views_as_modelled(self.views, model)[0]
        tr_idx, te_idx = split_indices(len(views), cfg.views.heldout_every)
        train_set = views.subset(tr_idx)
        pivot, scale = _pivot_and_scale(views)
        staged = tc.refine_poses_recipe == "staged"
        if model.kind == "whole":
            box = model.box
            res = whole_scene_resolution(train_set, views.aabb, box)
        else:  # staged: room for the blurred targets' halo (codesign.pose.joint): 3 sigma of the 4 px blur
            focal = float(train_set.intrinsics[0].fx)
            blur = 4.0 * min(1.0, float(train_set.intrinsics[0].width) / BLUR_REFERENCE_PX) if staged else 0.0
            pad = 3.0 * blur * scale / max(focal, 1e-6)
            box = torch.stack([views.aabb[0] - pad, views.aabb[1] + pad])
            res = finest_resolution(train_set, box)
        torch.manual_seed(cfg.scene.seed)
        field = make_field(tc.field, box, res, tc.density_levels, model.contraction)
        refiner = PoseRefiner(len(train_set), mode="camera", poses=train_set.c2w, pivot=pivot, translation_scale=scale)
        steps = int(tc.refine_poses_steps) or (STAGED_STEPS if staged else SHARP_STEPS)
        say(self.quiet, f"refining {len(train_set)} camera poses jointly with a field for {steps} steps "
                        + ("(blurred targets, grid levels opening coarse to fine)" if staged else
                           "(the field fits the given poses for the first half)"))
        if staged:
            # default_stages' blur (4 -> 2 -> 1 px) was measured at 64 px: scaled with the image, it stays the same
            # fraction of it (unscaled, it biases exact poses on small images).
            shrink = min(1.0, float(train_set.intrinsics[0].width) / BLUR_REFERENCE_PX)
            stages = [replace(st, blur_px=st.blur_px * shrink)
                      for st in default_stages(steps, pose_lr=tc.refine_poses_lr or STAGED_POSE_LR, field_lr=tc.lr or 1e-2)]
        else:
            stages = sharp_stages(steps, pose_lr=tc.refine_poses_lr or SHARP_POSE_LR, field_lr=tc.lr or 1e-2)
        batch_rays, n_samples = tc.rays(model.kind == "whole")
        train_joint(field, train_set, refiner, stages, c2f=True,
                    batch_rays=batch_rays, n_samples=n_samples, seed=cfg.scene.seed,
                    random_background=tc.random_background, progress=not self.quiet)
        given = self.views.c2w.to(torch.float32)
        # The images pin the cameras only up to a similarity of the whole set (the field moves with them), and
        # joint training drifts along it. The refined cameras are put back in the capture's own frame, where its
        # box and its held-out poses are given: the similarity that best maps their centres onto the given ones.
        refined, (s, R, _) = align_cameras(refiner.corrected_poses().detach().double(), given[tr_idx].double())
        refined = refined.to(torch.float32)
        refined[:, 3] = torch.tensor([0.0, 0.0, 0.0, 1.0])
        c2w = given.clone()
        c2w[tr_idx] = refined
        rot, dist = _corrections(given[tr_idx], refined)
        save_checkpoint(run.file(self.outputs[0]), {"c2w": c2w, "given": given})
        metrics = {"pose.refined": True, "pose.steps": steps,
                   "pose.mean_correction_deg": float(rot.mean()), "pose.mean_correction_m": float(dist.mean()),
                   "pose.max_correction_deg": float(rot.max()),
                   "pose.frame_drift_deg": float(rotation_error_deg(R, torch.eye(3, dtype=R.dtype))),
                   "pose.frame_drift_scale": 1.0 / float(s), "timing.pose_s": time.perf_counter() - t0}
        say(self.quiet, f"poses refined: mean correction {metrics['pose.mean_correction_deg']:.3f} deg, "
                        f"{metrics['pose.mean_correction_m']:.4g} (scene units)")
        return replace(self.views, c2w=c2w), metrics

    def load(self, run: RunFolder) -> ViewDataset:
        st = load_checkpoint(run.path / self.outputs[0])
        if tuple(st["c2w"].shape) != (len(self.views), 4, 4) or not st["given"].equal(self.views.c2w.to(torch.float32)):
            raise InputError(f"{run.path / self.outputs[0]} holds the poses of another capture than this run's; "
                             "resume with the dataset it was started with")
        return replace(self.views, c2w=st["c2w"])


def write_refined_transforms(source: Path, c2w: Tensor, out: Path) -> Path:
    """Write the transforms.json ``source`` with every frame's ``transform_matrix`` replaced by ``c2w`` (N, 4, 4),
    atomically, to ``out``; every other key is kept, file paths (``file_path``, ``mask_path``,
    ``depth_file_path``) made absolute so the file loads from its new place.

    The matrices are written as the exact decimal of each float32 entry (JSON's shortest round-trip form of
    the double), so :func:`codesign.data.blender.load_transforms` reads ``c2w`` back bit for bit.
    """
    json_path = source if source.suffix == ".json" else source / "transforms.json"
    meta = json.loads(json_path.read_text(encoding="utf-8"))
    frames = meta["frames"]
    if len(frames) != c2w.shape[0]:
        raise ValueError(f"write_refined_transforms: {len(frames)} frames in {json_path}, {c2w.shape[0]} poses")
    base = json_path.parent.resolve()
    poses = c2w.detach().to("cpu", torch.float32).to(torch.float64)
    for frame, T in zip(frames, poses):
        frame["transform_matrix"] = T.tolist()
        for key in ("file_path", "mask_path", "depth_file_path"):
            if frame.get(key):
                frame[key] = os.path.normpath(str(base / str(frame[key])))
    return atomic_write_json(out, meta)


def _confidence(field, views: ViewDataset, c2w: Tensor, *, pivot: Tensor, scale: float, render_kw: dict,
                seed: int) -> dict[str, Tensor]:
    """Per camera: rotation / translation standard deviations along the least-pinned axes, residual variance."""
    from codesign.pose.gauss_newton import ResidualRays, pose_information

    rays = ResidualRays(per_view=1024, mask_weight=1.0 if views.masks is not None else 0.0, seed=seed)
    info = pose_information(field, views, c2w.to(torch.float32), pivot=pivot, translation_scale=scale,
                            render_kw=render_kw, rays=rays)
    trans = torch.linalg.eigvalsh(info.covariance[:, :3, :3])[:, -1].clamp_min(0).sqrt() * scale
    return {"rotation_std_deg": info.rotation_std_deg(), "translation_std": trans, "residual": info.noise}


def finish_capture_poses(scene: Scene, run: RunFolder, source: Path, given: ViewDataset, refined: ViewDataset,
                         base, aabb: Tensor, *, quiet: bool = False) -> dict[str, Any]:
    """After the base stage: test-time pose optimisation of the held-out views and their scores there, each
    camera's confidence, the refined poses and the confidence written next to the checkpoint; returns metrics."""
    from codesign.base_field import resolve_scene_model, split_indices, views_as_modelled
    from codesign.evaluation import evaluate_views
    from codesign.pose.evaluate import test_time_optimize
    from codesign.pose.refine import PhotometricSchedule

    cfg = scene.cfg
    t0 = time.perf_counter()
    model = resolve_scene_model(cfg.train.scene_model, given)
    views = views_as_modelled(refined, model)[0]
    tr_idx, te_idx = split_indices(len(views), cfg.views.heldout_every)
    pivot, scale = _pivot_and_scale(given)
    rkw = {"aabb": aabb, "near": 0.0, "far": 1e6, **base.renderer_kwargs()}
    c2w = views.c2w.clone()
    metrics: dict[str, Any] = {"pose.test_time_steps": TEST_TIME_STEPS}
    if te_idx:
        test = views.subset(te_idx)
        say(quiet, f"optimising the poses of {len(test)} held-out views against the trained field "
                   f"({TEST_TIME_STEPS} steps each)")
        schedule = PhotometricSchedule(steps=TEST_TIME_STEPS, lr=1e-3, lr_end=1e-4, n_rays=1024, seed=cfg.scene.seed)
        tto = test_time_optimize(base.field, test, test.c2w, schedule=schedule, pivot=pivot, translation_scale=scale,
                                 render_kw=rkw)
        tto = tto.detach().to(torch.float32)
        tto[:, 3] = torch.tensor([0.0, 0.0, 0.0, 1.0])
        c2w[te_idx] = tto
        ev = evaluate_views(base.field, replace(test, c2w=tto), supersample=cfg.train.eval_supersample, **rkw)["mean"]
        metrics.update({"heldout.psnr_test_time_pose": ev["psnr_object"],
                        "heldout.psnr_full_test_time_pose": ev["psnr_full"],
                        "heldout.ssim_test_time_pose": ev["ssim"]})
    metrics["timing.test_time_pose_s"] = time.perf_counter() - t0
    conf = _confidence(base.field, views, c2w, pivot=pivot, scale=scale, render_kw=rkw, seed=cfg.scene.seed)
    rot, dist = _corrections(given.c2w, c2w)
    names = list(given.names) if given.names else [f"view {i}" for i in range(len(given))]
    # Each camera against the median of its own split: the field was trained on the training views and has only
    # test-time poses for the held-out ones, whose residuals are larger for that alone.
    split_median = {name: float(conf["residual"][idx].median()) if idx else 1.0
                    for name, idx in (("train", tr_idx), ("heldout", te_idx))}
    dist_to_centre = (c2w[:, :3, 3] - pivot).norm(dim=-1)
    cams = []
    for i in range(len(given)):
        r_std, t_std = float(conf["rotation_std_deg"][i]), float(conf["translation_std"][i])
        K = given.intrinsics[i]
        pixel_deg = math.degrees(math.atan(1.0 / max(K.fx, K.fy)))  # one pixel's angle at the image centre
        pixel_width = float(dist_to_centre[i]) / max(K.fx, K.fy)  # what one pixel covers at the scene's centre
        split = "heldout" if i in te_idx else "train"
        rel = float(conf["residual"][i]) / max(split_median[split], 1e-30)
        cams.append({"name": names[i], "split": split,
                     "correction_deg": float(rot[i]), "correction_m": float(dist[i]),
                     "rotation_std_deg": r_std, "translation_std": t_std,
                     "rotation_std_px": r_std / pixel_deg, "translation_std_px": t_std / pixel_width,
                     "residual_vs_median": rel,
                     "open": bool(not math.isfinite(r_std) or not math.isfinite(t_std) or r_std > OPEN_PIXELS * pixel_deg
                                  or t_std > OPEN_PIXELS * pixel_width),
                     "poorly_explained": bool(rel > POOR_RESIDUAL_FACTOR)})
    conf_path = atomic_write_json(run.file("checkpoints/pose_confidence.json"), jsonable({
        "cameras": cams,
        "open_if": {"rotation_std_px_above": OPEN_PIXELS, "translation_std_px_above": OPEN_PIXELS},
        "poorly_explained_if": {"residual_vs_median_above": POOR_RESIDUAL_FACTOR, "median_of": "the camera's split"},
        "about": "standard deviations (and in pixels: the camera's pixel angle; the width a pixel covers at the scene's "
                 "centre): the Cramer-Rao bound of each camera's pose given the base field "
                 "(codesign.pose.gauss_newton.pose_information), along its least-pinned axes; corrections: from "
                 "the given pose to the written one (held-out views: after test-time pose optimisation)"}))
    tf_path = write_refined_transforms(source, c2w, run.file("checkpoints/transforms.json"))
    open_names = [c["name"] for c in cams if c["open"]]
    poor = [c["name"] for c in cams if c["poorly_explained"]]
    moved = [f"{c['name']} ({c['correction_deg']:.1f} deg)" for c in cams if c["correction_deg"] > 2.0]
    if moved:
        say(quiet, f"poses corrected by more than 2 deg: {', '.join(moved)}")
    if open_names:
        say(False, f"warning: the images leave the pose of {len(open_names)} camera(s) open: {', '.join(open_names)} "
                   f"(see {conf_path.name})")
    if poor:
        hint = ("; for poses degrees off, --set train.refine_poses_recipe=staged"
                if cfg.train.refine_poses_recipe == "sharp" else "")
        say(False, f"warning: the field explains {len(poor)} camera(s) poorly at their refined pose (pose or image "
                   f"may still be wrong{hint}): {', '.join(poor)}")
    metrics.update({"pose.open_cameras": open_names, "pose.poorly_explained_cameras": poor,
                    "pose.transforms": str(run.final / "checkpoints" / tf_path.name),
                    "pose.confidence": str(run.final / "checkpoints" / conf_path.name)})
    return metrics
