"""The commands behind the CLI (and the notebooks): ``run_optimize``, ``run_train``, ``run_evaluate``,
``run_crosscheck``, ``run_synth``, on top of the modules that hold each concern, in data-flow order:

* :mod:`codesign.scene`       scene file → config → mesh → views and frames; the estimator;
* :mod:`codesign.base_field`  the base field: factory, checkpoints, training;
* :mod:`codesign.scoring`     held-out scores, the size of the change, the Wilcoxon test;
* :mod:`codesign.stages`      the stages of ``codesign optimize``, one module each, behind one protocol
  (:class:`codesign.stages.Stage`: inputs, outputs, done marker):

  1. ``base``         train the base field on the scene's views (or load ``--base``), score held-out views;
  2. ``poses``        align each frame's object pose to its photo (``optimize.refine_object_pose``);
  3. the held-out scores of the unperturbed object (what co-design and the sweep measure against);
  4. ``codesign``     optimise the perturbation (checkpointed); held-out scores after, size of the change, Wilcoxon;
  5. ``bake``         bake Δ into the mesh's UV texture, render the baked mesh (pyrender) and score it;
  6. ``crosscheck``   Mitsuba 3 renders of the original and baked mesh under several lights (optional);
  7. ``lambda_sweep`` λ sweep for the Pareto front (``--sweep``);
  8. the report.

Every stage writes into a :class:`~codesign.runfolder.RunFolder` atomically and marks itself done, so
``--resume`` loads the finished stages' outputs and redoes only the stage that was interrupted, continuing it
from its checkpoint where it has one. The names these modules export are importable from here as before.
"""

from __future__ import annotations

import json
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from codesign.base_field import (
    FIELD_KINDS,  # noqa: F401 (re-exported)
    BaseModel,
    finest_resolution,
    load_base,
    make_field,
    save_base,  # noqa: F401 (re-exported)
    split_views,
    train_base,
)
from codesign.config import config_to_dict
from codesign.errors import InputError
from codesign.progress import say as _say
from codesign.runfolder import RunFolder, write_json
from codesign.scene import (
    Scene,
    build_frames,
    load_scene,
    load_scene_estimator,
    resolved_tables,  # noqa: F401 (re-exported)
    scene_views,  # noqa: F401 (re-exported)
    source_dataset,
    target_region,  # noqa: F401 (re-exported)
    views_matching_frames,  # noqa: F401 (re-exported)
)
from codesign.scoring import (
    change_size,
    heldout_scores,
    paired_score,  # noqa: F401 (re-exported)
    render_composites,  # noqa: F401 (re-exported)
    save_images,
    score_frames,
)
from codesign.stages.bake import BakeStage
from codesign.stages.base import BaseStage
from codesign.stages.codesign import (
    CodesignStage,
    load_perturbation,  # noqa: F401 (re-exported)
    make_budget,  # noqa: F401 (re-exported)
    make_perturbation,  # noqa: F401 (re-exported)
    optimise_perturbation,
)
from codesign.stages.codesign import task_loss as _task_loss
from codesign.stages.crosscheck import CrosscheckStage
from codesign.stages.lambda_sweep import LambdaSweepStage
from codesign.stages.poses import PosesStage

__all__ = [
    "Scene",
    "BaseModel",
    "load_scene",
    "make_field",
    "train_base",
    "load_base",
    "build_frames",
    "score_frames",
    "change_size",
    "run_optimize",
    "SceneOverrides",
    "run_train",
    "run_evaluate",
    "run_crosscheck",
    "run_synth",
    "optimise_perturbation",
    "load_scene_estimator",
    "heldout_scores",
    "split_views",
    "finest_resolution",
]

_PREFIXED = ("procedural", "zoo", "shared")  # scene-file path prefixes that are not paths
_VIDEO_FRAMES = 32  # frames of ``codesign train``'s path video


# ------------------------------------------------------------------------------------------ codesign optimize


def _stage_base(scene: Scene, run: RunFolder, base_checkpoint: Path | None, quiet: bool) -> tuple[BaseModel, Tensor]:
    """The base field: the ``--base`` checkpoint (an input of the run, not one of its stages), else the base stage."""
    if base_checkpoint is not None:
        base, aabb = load_base(base_checkpoint)
        run.update_metrics({"base.checkpoint": str(Path(base_checkpoint).resolve())})
        return base, aabb
    return BaseStage(scene=scene, quiet=quiet).run(run)


CLI_PATHS = ("mesh", "estimator")
"""The scene's paths a command line may give (:func:`codesign.scene.load_scene`'s ``cli_paths``)."""


@dataclass(frozen=True)
class SceneOverrides:
    """What the command line changes in a scene file, for the ``run_*`` commands (``--set`` and the named options)."""

    tables: dict[str, dict[str, Any]] = field(default_factory=dict)
    """``{table: {key: value}}`` over the scene file's tables (``{"optimize": {"steps": 7}}``)."""
    paths: dict[str, str | Path] = field(default_factory=dict)
    """``--mesh`` / ``--estimator``: ``{"mesh": ..., "estimator": ...}``, resolved against the working directory
    (a scene file's own paths are resolved against its folder)."""

    def __post_init__(self) -> None:
        if not isinstance(self.tables, dict) or not all(isinstance(kv, dict) for kv in self.tables.values()):
            raise TypeError(f"SceneOverrides: tables must be {{table: {{key: value}}}}, got {self.tables!r}")
        unknown = sorted(set(self.paths) - set(CLI_PATHS))
        if unknown:
            raise ValueError(f"SceneOverrides: paths may name only {', '.join(CLI_PATHS)}, got {', '.join(unknown)}")


def _scene_overrides(overrides: SceneOverrides | dict | None) -> SceneOverrides:
    """A plain ``{table: {key: value}}`` dict (or None) as :class:`SceneOverrides` with no paths."""
    return overrides if isinstance(overrides, SceneOverrides) else SceneOverrides(tables=dict(overrides or {}))


def run_optimize(
    scene_path: str | Path, *, out: str | Path, base_checkpoint: Path | None = None, sweep: bool = False,
    resume: bool = False, force: bool = False, quiet: bool = False, overrides: SceneOverrides | dict | None = None,
) -> Path:
    """``codesign optimize``: every stage (module doc); returns the report's path.

    ``overrides``: what the command line changes in the scene file (:class:`SceneOverrides`); a plain dict is its
    ``tables`` alone (``{table: {key: value}}``, as :func:`codesign.sweep.run_trial` passes them).
    """
    t_all = time.perf_counter()
    overrides = _scene_overrides(overrides)
    # Validate everything (scene, mesh, estimator, frames) before touching --out.
    scene = load_scene(scene_path, overrides.tables, overrides.paths)
    estimator = load_scene_estimator(scene)
    task = getattr(estimator, "task", "segmentation")
    _task_loss(scene.cfg.optimize.loss, task)  # a loss the estimator's task cannot take: say so now
    frames = build_frames(scene)
    if not frames.train or not frames.heldout:
        raise InputError("the scene needs optimisation and held-out frames (frames.train_backgrounds / heldout_backgrounds)")
    scene, footprint = views_matching_frames(scene, frames.train + frames.heldout, quiet=quiet or base_checkpoint is not None)
    run = RunFolder.open(out, force=force, resume=resume)
    run.write_config(resolved_tables(scene))
    cfg = scene.cfg
    run.update_metrics({"views.frames_footprint_ratio": footprint,
                        "views.resolution": list(cfg.views.resolution)})
    run.update_metrics({"scene.name": cfg.scene.name, "scene.mesh": scene.mesh_path,
                        "scene.estimator": str(scene.card_path), "optimize.preset": cfg.optimize.preset,
                        "scene.target": cfg.frames.target_mask or "silhouette"})

    base, aabb = _stage_base(scene, run, base_checkpoint, quiet)
    if cfg.optimize.refine_object_pose:  # pose plug-in (issue 7): align each frame's object pose to its photo first
        frames = PosesStage(base=base, aabb=aabb, frames=frames, steps=cfg.optimize.refine_object_pose_steps,
                            seed=cfg.scene.seed, quiet=quiet).run(run)
    if hasattr(estimator, "parity") and estimator.parity is not None:
        run.update_metrics({"estimator.onnx_parity_max_abs": estimator.parity})
    train_frames = frames.train[: cfg.optimize.max_train_frames or None]
    _say(quiet, f"{len(train_frames)} optimisation frames, {len(frames.heldout)} held-out frames")

    # Before: the unperturbed base render in the held-out frames (scored anew while a stage that needs it is to do).
    before_img = before = None
    if not CodesignStage.done(run) or (sweep and not LambdaSweepStage.done(run)):
        before_img, before = heldout_scores(scene, base, aabb, frames.heldout, estimator)
        run.update_metrics({"heldout.before.iou": float(before["iou"].mean()),
                            "heldout.before.mean_prob": float(before["mean_prob"].mean()),
                            "heldout.before.success_rate": float(before["success"].mean()),
                            "heldout.frames": len(frames.heldout), "estimator.task": task})
        save_images(run, "before", frames.heldout, before_img, before["prob"])
        _say(quiet, f"held-out before: success rate {before['success'].mean():.3f}, IoU {before['iou'].mean():.3f}")

    codesign = CodesignStage(scene=scene, base=base, aabb=aabb, train_frames=train_frames, heldout=frames.heldout,
                             estimator=estimator, before=(before_img, before), quiet=quiet).run(run)
    baked_mesh = BakeStage(scene=scene, perturbation=codesign.perturbation, base=base, aabb=aabb,
                           frames=frames.heldout, estimator=estimator, quiet=quiet).run(run)
    if cfg.crosscheck.enabled:
        CrosscheckStage(scene=scene, baked_mesh=baked_mesh, frames=frames.heldout, estimator=estimator,
                        nerf_gain=codesign.nerf_gain, base=base, aabb=aabb, quiet=quiet).run(run)
    if sweep:
        LambdaSweepStage(scene=scene, base=base, aabb=aabb, train_frames=train_frames, heldout=frames.heldout,
                         estimator=estimator, before_img=before_img, quiet=quiet).run(run)

    run.update_metrics({"timing.total_s": time.perf_counter() - t_all})
    from codesign.report import write_report

    write_report(run.path)
    final = run.complete()
    return final / "report.html"


# --------------------------------------------------------------------------------------- the other commands


def run_train(source: str | Path, *, out: str | Path, resume: bool = False, force: bool = False, quiet: bool = False,
              video: bool | None = None, overrides: SceneOverrides | dict | None = None) -> Path:
    """``codesign train``: base field on a scene's synthesised views or a dataset; writes metrics.json.

    What the field models is :func:`codesign.base_field.resolve_scene_model`'s choice (``train.scene_model``:
    masks → the object only; no masks → the whole scene, contracted; LLFF → NDC), said in one line and recorded
    (``scene.*``). A dataset (a real capture) follows the real-capture protocol (:func:`codesign.scene.source_dataset`): its
    scene box said in one line and recorded (``scene_box.*``), every 8th view held out, ``train.downscale``,
    held-out PSNR (``heldout.psnr_full``) and SSIM on the whole image, and ``video`` (default: on for datasets,
    off for scene files) a 32-frame path video through the training cameras, ``images/path.gif``.
    With ``train.refine_poses`` (``--refine-poses``, transforms.json datasets) the cameras' poses are refined first
    and the base field trained at them (:mod:`codesign.stages.capture_poses`: ``pose.*`` metrics, held-out scores
    after test-time pose optimisation, ``checkpoints/transforms.json`` and ``checkpoints/pose_confidence.json``).
    """
    overrides = _scene_overrides(overrides)
    scene, ds = source_dataset(Path(source), overrides.tables, overrides.paths, quiet)
    if ds is not None and ds.depths is None and scene.cfg.train.depth_prior_weight > 0:
        raise InputError(f"train.depth_prior_weight = {scene.cfg.train.depth_prior_weight:g} needs views with depth "
                         f"maps; {source} has none")
    from codesign.base_field import resolve_scene_model

    model = resolve_scene_model(scene.cfg.train.scene_model, ds)  # object / whole / NDC: bad input stops here
    refine = scene.cfg.train.refine_poses
    if refine:
        from codesign.stages.capture_poses import check_refinable

        check_refinable(ds, Path(source), scene.cfg.train.field)
    run = RunFolder.open(out, force=force, resume=resume)
    if ds is not None:  # which box and why, and what the field models, one line each, once the input is valid
        from codesign.data.bounds import SceneBox

        _say(quiet, SceneBox(ds.aabb, ds.aabb_source).describe())
        _say(quiet, model.describe())
    tables = resolved_tables(scene) if scene.mesh is not None else config_to_dict(scene.cfg)
    run.write_config(tables)
    if ds is not None:  # a dataset, not a scene: rerun with `codesign train DATASET` (run.json keeps the path)
        run.mark_stage("dataset", str(Path(source).resolve()))
    frames = _VIDEO_FRAMES if (video if video is not None else ds is not None) else 0
    views = ds
    if refine:  # the staged joint recipe first; the base field is then trained at the refined poses
        from codesign.stages.capture_poses import CapturePosesStage

        views = CapturePosesStage(scene=scene, views=ds, quiet=quiet).run(run)
    base, aabb = BaseStage(scene=scene, views=views, flat=True, quiet=quiet, video_frames=frames).run(run)  # heldout.psnr, ...
    run.update_metrics({"base.checkpoint": str(run.final / "checkpoints" / "base.pt")})
    if refine:
        from codesign.stages.capture_poses import finish_capture_poses

        run.update_metrics(finish_capture_poses(scene, run, Path(source), ds, views, base, aabb, quiet=quiet))
    elif ds is not None:
        run.update_metrics({"pose.refined": False})
    if ds is not None:
        run.update_metrics({"dataset.path": str(Path(source).resolve()), "dataset.views": len(ds),
                            "dataset.downscale": scene.cfg.train.downscale or (8 if ds.ndc else 1),
                            "dataset.heldout": f"views i with i % {scene.cfg.views.heldout_every} == 0"})
    final = run.complete()
    ev = json.loads((final / "metrics.json").read_text())["heldout"]
    _say(quiet, f"held-out PSNR {ev['psnr']:.2f} dB (object), {ev['psnr_full']:.2f} dB (whole image), "
                f"SSIM {ev['ssim']:.3f} on {ev.get('views', '?')} views")
    return final / "metrics.json"


def run_evaluate(run_dir: str | Path, *, video: bool = False, quiet: bool = False) -> Path:
    """``codesign evaluate``: re-score a run's base field on its held-out views (and render an orbit GIF)."""
    from codesign.evaluation import evaluate_views, orbit_poses, write_orbit_gif, write_path_video
    from codesign.runfolder import jsonable

    run_dir = Path(run_dir)
    cfg_path, ckpt = run_dir / "config.toml", run_dir / "checkpoints" / "base.pt"
    if not cfg_path.exists() or not ckpt.exists():
        raise InputError(f"{run_dir} is not a completed codesign run (needs config.toml and checkpoints/base.pt)")
    tables = tomllib.loads(cfg_path.read_text())
    base, aabb = load_base(ckpt)
    run_state = json.loads((run_dir / "run.json").read_text()) if (run_dir / "run.json").exists() else {}
    dataset = run_state.get("stages", {}).get("dataset")
    if dataset:  # the run's own config: its hold-out, downscale ... (config.toml holds every table)
        scene, ds = source_dataset(Path(dataset), {k: v for k, v in tables.items() if isinstance(v, dict)}, None, quiet)
    else:
        mesh = tables["object"]["mesh"]
        trusted = None if mesh.split(":", 1)[0] in ("procedural", "shared") else {"mesh": mesh}  # written by us
        scene = load_scene(cfg_path, cli_paths=trusted, need_estimator=False)
        ds = scene_views(scene, progress=not quiet)
    if dataset:  # a capture: scored on the views as trained (whole scene: no masks; object: over the background)
        from codesign.base_field import resolve_scene_model, views_as_modelled

        ds = views_as_modelled(ds, resolve_scene_model(scene.cfg.train.scene_model, ds))[0]
    train_set, test_set = split_views(ds, scene.cfg.views.heldout_every)
    rkw = {"aabb": aabb, "near": 0.0, "far": 1e6, **base.renderer_kwargs()}
    ev = evaluate_views(base.field, test_set, supersample=scene.cfg.train.eval_supersample, **rkw)["mean"]
    m = json.loads((run_dir / "metrics.json").read_text()) if (run_dir / "metrics.json").exists() else {}
    m.setdefault("evaluate", {}).update({k: jsonable(v) for k, v in ev.items() if not isinstance(v, (list, dict))})
    if video and dataset:  # a capture: its up axis is unknown, so a path through its training cameras
        box = aabb if base.contraction is None else ds.aabb  # a whole-scene field's own box is the contraction box
        path = write_path_video(base.field, train_set, box, run_dir / "images" / "path.gif",
                                background=torch.tensor(test_set.background), **rkw)
        m["evaluate"]["video"] = str(path)
    elif video:
        centre = aabb.mean(dim=0)
        radius = float(torch.linalg.norm(test_set.c2w[0, :3, 3] - centre))
        path = write_orbit_gif(base.field, test_set.intrinsics[0], orbit_poses(centre, radius), run_dir / "images" / "orbit.gif",
                               background=torch.tensor(test_set.background), **rkw)
        m["evaluate"]["orbit"] = str(path)
    write_json(run_dir / "metrics.json", m)
    return run_dir / "metrics.json"


def run_crosscheck(run_dir: str | Path, *, spp: int | None = None, quiet: bool = False) -> Path:
    """``codesign crosscheck``: (re)run the Mitsuba cross-check of a completed optimize run."""
    from codesign.data.procedural import load_mesh

    run_dir = Path(run_dir)
    mfile, cfg_path = run_dir / "metrics.json", run_dir / "config.toml"
    baked = run_dir / "texture" / "baked.obj"
    if not (mfile.exists() and cfg_path.exists() and baked.exists()):
        raise InputError(f"{run_dir} is not a completed codesign optimize run (needs metrics.json, config.toml, texture/baked.obj)")
    tables = tomllib.loads(cfg_path.read_text())
    cli = {k: v for k, v in (("mesh", tables["object"]["mesh"]), ("estimator", tables["estimator"]["card"]))
           if not v.split(":", 1)[0] in _PREFIXED}
    scene = load_scene(cfg_path, cli_paths=cli)
    m = json.loads(mfile.read_text())
    gain = float(m["heldout"]["after"]["iou"]) - float(m["heldout"]["before"]["iou"])
    run = RunFolder(run_dir, run_dir, resumed=True)
    frames = build_frames(scene)
    estimator = load_scene_estimator(scene)
    base, aabb = load_base(run_dir / "checkpoints" / "base.pt")
    CrosscheckStage(scene=scene, baked_mesh=load_mesh(str(baked)), frames=frames.heldout, estimator=estimator,
                    nerf_gain=gain, base=base, aabb=aabb, spp=spp, quiet=quiet).run(run, redo=True)
    from codesign.report import write_report

    write_report(run_dir)
    return mfile


def run_synth(scene_path: str | Path, *, out: str | Path, force: bool = False,
              overrides: SceneOverrides | dict | None = None, quiet: bool = False) -> Path:
    """``codesign synth``: the scene's views as a transforms.json dataset and its frames as frames.json."""
    from codesign.data.blender import write_transforms
    from codesign.data.frames import save_frames

    overrides = _scene_overrides(overrides)
    scene = load_scene(scene_path, overrides.tables, overrides.paths, need_estimator=False)
    run = RunFolder.open(out, force=force)
    ds = scene_views(scene, progress=not quiet)
    path = write_transforms(ds, run.path / "views")
    save_frames(build_frames(scene), run.path / "frames")
    run.write_config(resolved_tables(scene))
    final = run.complete()
    return final / "views" / Path(path).name
