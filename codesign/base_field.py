"""The base field: the frozen NeRF of the object that co-design perturbs.

* :func:`make_field` builds a fresh field (``fast``: multi-resolution grid, or ``vanilla``: seed 002's MLP), its
  finest grid level from :func:`finest_resolution` (what the views can resolve);
* :class:`BaseModel` is a trained field with the sampling it was trained with;
* :func:`save_base` / :func:`load_base` write and read its checkpoint (``checkpoints/base.pt``, the format of
  ``codesign train`` and ``optimize --base``);
* :func:`resolve_scene_model` decides what it models: the object alone (masks) or the whole, unbounded scene
  (no masks: a contracted field), or a forward-facing capture in NDC (:class:`SceneModel`); for the object
  alone, a capture's photos are composited over the background colour by their masks
  (:func:`composite_over_background`);
* :func:`train_base` trains one on the scene's views (:func:`split_views`: every n-th view held out) and scores
  it on the held-out views. The resumable stage around it is :mod:`codesign.stages.base`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import torch
from torch import Tensor, nn

from codesign.config import TrainCfg
from codesign.data.types import ViewDataset
from codesign.errors import InputError, first_line
from codesign.io import load_checkpoint, save_checkpoint
from codesign.progress import say
from codesign.runfolder import RunFolder, write_json
from codesign.render.contraction import FAR_BOX_SIDES
from codesign.scene import Scene, scene_views

__all__ = [
    "FIELD_KINDS",
    "BaseModel",
    "SceneModel",
    "resolve_scene_model",
    "views_as_modelled",
    "split_indices",
    "finest_resolution",
    "make_field",
    "save_base",
    "load_base",
    "split_views",
    "train_base",
]

FIELD_KINDS = ("fast", "vanilla")


def finest_resolution(views: ViewDataset, aabb: Tensor) -> int:
    """Finest grid resolution the views support: one cell per finest pixel footprint on the object."""
    from codesign.fields import finest_grid_resolution

    centre = aabb.mean(dim=0)
    half = float((aabb[1] - aabb[0]).norm()) / 2
    dist = float((views.c2w[:, :3, 3] - centre).norm(dim=-1).min()) - half
    fx = max(K.fx for K in views.intrinsics)
    return finest_grid_resolution(aabb, fx, max(dist, 1e-3), max_res=512)


def make_field(kind: str, aabb: Tensor, finest_res: int = 128, density_levels: int = 0,
               contraction: str | None = None) -> nn.Module:
    """A fresh base field: ``fast`` (multi-resolution grid + tiny MLPs) or ``vanilla`` (seed 002's MLP).

    ``finest_res`` (fast field): the finest grid level, from :func:`finest_resolution` ("field capacity follows
    the data"); a 2^19-entry table per level keeps the optimiser's per-step cost low on a CPU.
    ``density_levels`` (fast field): coarsest levels feeding the density, 0 = all (see ``GridField``).
    ``contraction``: ``"linf"`` for a whole, unbounded scene, ``aabb`` then being the contraction box
    (:mod:`codesign.render.contraction`).
    """
    from codesign.fields import GridField, GridSpec, NerfMLP

    if kind == "fast":
        field = GridField(aabb=aabb, grid=GridSpec(finest_res=max(int(finest_res), 17), log2_table_size=19),
                          density_levels=int(density_levels) or None,
                          **({} if contraction is None else {"contraction": contraction}))
        field.finest_res = int(finest_res)  # what save_base records, so load_base rebuilds the same grid
        return field
    if kind == "vanilla":
        return NerfMLP(aabb=aabb, **({} if contraction is None else {"contraction": contraction}))
    raise InputError(f"train.field must be one of {FIELD_KINDS}, got {kind!r}")


@dataclass
class BaseModel:
    """A trained base field with what it takes to render it as in training."""

    field: nn.Module
    kind: str
    occupancy: Any
    n_samples: int
    n_importance: int
    contraction: str | None = None  # "linf": a whole-scene field, contracted by its aabb (the contraction box)

    def renderer_kwargs(self) -> dict:
        """Keyword arguments for :func:`codesign.render.renderer.render_rays` (AABB and bounds come separately;
        a whole-scene field adds its ``contraction_box`` and ``far``, which override them as in training)."""
        kw = {"n_samples": self.n_samples, "n_importance": self.n_importance, "occupancy": self.occupancy}
        if self.contraction is not None:
            box = self.field.aabb
            kw.update(contraction_box=box, far=FAR_BOX_SIDES * float((box[1] - box[0]).max()))
        return kw


def _base_state(base: BaseModel, aabb: Tensor) -> dict:
    st = {"kind": base.kind, "field": base.field.state_dict(), "aabb": aabb, "n_samples": base.n_samples,
          "n_importance": base.n_importance, "finest_res": int(getattr(base.field, "finest_res", 128)),
          "density_levels": int(getattr(base.field, "density_levels", 0))}
    if base.occupancy is not None:
        st["occupancy"] = base.occupancy.state_dict()
    if base.contraction is not None:
        st["contraction"] = base.contraction
    return st


def save_base(path: Path, base: BaseModel, aabb: Tensor) -> Path:
    """Write a base-field checkpoint (atomically) that :func:`load_base` reads back."""
    return save_checkpoint(path, _base_state(base, aabb))


def load_base(path: str | Path) -> tuple[BaseModel, Tensor]:
    """Load a base-field checkpoint written by :func:`save_base` (``codesign train`` / ``optimize``)."""
    from codesign.render.occupancy import OccupancyGrid

    path = Path(path)
    if not path.is_file():
        raise InputError(f"base checkpoint not found: {path}")
    st = load_checkpoint(path)
    for key in ("kind", "field", "aabb"):
        if key not in st:
            raise InputError(f"{path} is not a codesign base-field checkpoint (no {key!r})")
    aabb = st["aabb"]
    contraction = st.get("contraction")
    field = make_field(st["kind"], aabb, int(st.get("finest_res", 128)), int(st.get("density_levels", 0)), contraction)
    try:
        field.load_state_dict(st["field"])
    except RuntimeError as exc:
        raise InputError(f"{path}: the field's weights do not fit a {st['kind']} field ({first_line(exc)})") from None
    field.eval().requires_grad_(False)
    occ = None
    if "occupancy" in st:  # a contracted grid keeps the contraction box as scene_box (its aabb is the cube)
        box = st["occupancy"]["aabb" if contraction is None else "scene_box"]
        occ = OccupancyGrid(box, int(st["occupancy"]["density"].shape[0]), contraction=contraction)
        occ.load_state_dict(st["occupancy"])
    return BaseModel(field, st["kind"], occ, int(st.get("n_samples", 64)), int(st.get("n_importance", 0)),
                     contraction), aabb


MASKS_NEEDED = ("the object-only field (--object-only, train.scene_model = 'object') needs object masks; make "
                "them with `codesign photos2dataset PHOTOS --out DIR --auto-masks` (automatic GrabCut masks from the "
                "SfM points), or give each frame of transforms.json a mask_path (e.g. masks/NAME.png beside images/, "
                "white = object; photos2dataset --masks FOLDER writes them) or RGBA images whose alpha is the mask")


@dataclass(frozen=True)
class SceneModel:
    """What a base field models, and why (:func:`resolve_scene_model`).

    ``kind``: ``"object"`` (the object alone: masks supervise its opacity, the rest is the background
    colour), ``"whole"`` (the whole, unbounded scene: a contracted field, ``box`` the contraction box) or
    ``"ndc"`` (a forward-facing capture in NDC). ``reason``: why, for the one line :meth:`describe` prints.
    """

    kind: Literal["object", "whole", "ndc"]
    reason: str
    box: Tensor | None = None
    contraction: str | None = None

    def describe(self) -> str:
        """One line, in the style of the scene box's: ``scene model: whole scene, ... (no masks)``."""
        from codesign.data.bounds import format_box

        if self.kind == "whole":
            return (f"scene model: whole scene, space beyond {format_box(self.box)} (the cameras and the box above) "
                    f"contracted ({self.contraction.replace('linf', 'L-inf')}, mip-NeRF 360) {self.reason}")
        if self.kind == "ndc":
            return f"scene model: forward-facing, rays in NDC {self.reason}"
        return f"scene model: the object only, its opacity from the masks, the rest background colour {self.reason}"

    def as_metrics(self) -> dict[str, Any]:
        """Flat metrics: ``scene.model``, ``scene.reason``, and for the whole scene ``scene.contraction`` and
        ``scene.contraction_box.min`` / ``.max``."""
        m: dict[str, Any] = {"scene.model": self.kind, "scene.reason": self.reason}
        if self.box is not None:
            m.update({"scene.contraction": self.contraction, "scene.contraction_box.min": [float(v) for v in self.box[0]],
                      "scene.contraction_box.max": [float(v) for v in self.box[1]]})
        return m


def resolve_scene_model(choice: str, views: ViewDataset | None, scene_box: Tensor | None = None) -> SceneModel:
    """The scene model for ``train.scene_model = choice`` (``auto`` / ``object`` / ``whole``) and the views.

    ``views=None``: a scene file's synthesised views (the object alone on a background colour, with masks).
    ``auto``: masks → object; a forward-facing (NDC) capture → NDC; else the whole scene. ``object`` without
    masks and ``whole`` on a scene file raise :class:`InputError`; ``whole`` on a capture with masks ignores
    them, on an NDC capture trains it unbounded instead. The whole scene's contraction box is
    :func:`codesign.render.contraction.contraction_box` of ``scene_box`` (default ``views.aabb``) and the cameras.
    """
    from codesign.render.contraction import contraction_box

    if choice not in ("auto", "object", "whole"):
        raise InputError(f"train.scene_model must be auto, object or whole, got {choice!r}")
    if views is None:
        if choice == "whole":
            raise InputError("--whole-scene (train.scene_model = 'whole') is for captures: a scene file's views show "
                             "the object alone on a background colour; train it object-only")
        return SceneModel("object", "(a scene file: synthesised views with masks)")
    has_masks = views.masks is not None
    if choice == "object" and not has_masks:
        raise InputError(f"this capture has no masks: {MASKS_NEEDED}")
    if choice == "object" or (choice == "auto" and has_masks):
        return SceneModel("object", "(--object-only)" if choice == "object" else "(the capture has masks)")
    if choice == "auto" and views.ndc:
        return SceneModel("ndc", "(a forward-facing LLFF capture)")
    box = scene_box if scene_box is not None else views.aabb
    if box is None:
        raise InputError("the whole-scene field needs a scene box (codesign.data.bounds.resolve_scene_box)")
    why = "(--whole-scene)" if choice == "whole" else "(no masks)"
    return SceneModel("whole", why, contraction_box(box, views.c2w[:, :3, 3]), "linf")


def composite_over_background(views: ViewDataset, tol: float = 2.0 / 255.0) -> tuple[ViewDataset, bool]:
    """Photos with object masks, for the object-only field: each image composited over the dataset's background
    colour by its mask (``rgb m + bg (1 - m)``), unless it already is (every pixel outside the masks within
    ``tol`` of the colour: views this project synthesised, RGBA images the loader composited). The field
    renders the object over that colour, so a photo's room behind the object would otherwise be a target
    it can only miss (and a random-background target, ``rgb + (1 - m)(bg' - bg)``, would be wrong).
    Returns the views and whether they were composited."""
    if views.masks is None:
        return views, False
    bg = torch.tensor(views.background, dtype=views.images.dtype)
    m = views.masks[..., None].to(views.images.dtype)
    outside = views.masks < 0.5
    if not bool(outside.any()) or float((views.images[outside] - bg).abs().max()) <= tol:
        return views, False
    return replace(views, images=views.images * m + bg * (1.0 - m)), True


def views_as_modelled(views: ViewDataset, model: SceneModel, synthesised: bool = False) -> tuple[ViewDataset, bool]:
    """The views as a field of ``model`` trains on and is scored on: the whole scene without masks (the masks,
    if ``--whole-scene`` kept any, are not the scene's) and without NDC; a capture's photos for the object only
    composited over the background colour by their masks (:func:`composite_over_background`; a scene file's
    ``synthesised`` views already are). Returns the views and whether they were composited."""
    if model.kind == "whole":
        return replace(views, masks=None, ndc=False), False
    if model.kind == "object" and not synthesised:
        return composite_over_background(views)
    return views, False


def whole_scene_resolution(views: ViewDataset, scene_box: Tensor, box: Tensor, max_res: int = 1024) -> int:
    """Finest level of a whole-scene grid: the cells per metre the views resolve on the scene box's contents
    (:func:`finest_resolution`) over the contracted cube, which spans twice the contraction ``box``."""
    res_obj = finest_resolution(views, scene_box)
    per_m = res_obj / float((scene_box[1] - scene_box[0]).max())
    return int(min(max(math.ceil(2.0 * per_m * float((box[1] - box[0]).max())), 17), max_res))


def split_indices(n: int, every: int) -> tuple[list[int], list[int]]:
    """Training and held-out view indices of ``n`` views: every ``every``-th held out (LLFF's llffhold)."""
    return [i for i in range(n) if i % every != 0], [i for i in range(n) if i % every == 0]


def split_views(views: ViewDataset, every: int) -> tuple[ViewDataset, ViewDataset]:
    """Every ``every``-th view held out (LLFF's llffhold, :func:`split_indices`); the rest train."""
    train, test = split_indices(len(views), every)
    return views.subset(train), views.subset(test)


SHORT_TRAINING_S = 60.0
"""Below this time budget, or below :data:`SHORT_TRAINING_STEPS`, ``mlp_kernel = "auto"`` does not measure: eager float32."""
SHORT_TRAINING_STEPS = 1000


def _load_mlp_kernel(field: nn.Module, kernel: str, precision: str, announce) -> None:
    """Build (or find) the fused MLP kernel now, saying so, where training may use it (float32 on CPU): a machine
    that has not run ``make`` compiles it here (~30 s), before the training budget starts, not silently in it."""
    on_cpu = next(field.parameters()).device.type == "cpu"
    if on_cpu and kernel in ("auto", "fused") and precision != "bfloat16":
        from codesign.extensions import load_mlp_ext

        load_mlp_ext(announce=announce)


def choose_training_kernel(field: nn.Module, tc: TrainCfg, announce=None):
    """Set the fast field's MLP kernel and precision for training from ``[train]`` ``mlp_kernel`` / ``mlp_precision``.

    Fixed values are taken as they are. ``auto`` measures (:func:`codesign.fields.kernels.choose_mlp_kernel`,
    cached per machine) among the candidates the fixed key leaves, unless the training is short (a first compile
    would cost more than it saves): then eager float32. Returns the :class:`~codesign.fields.kernels.KernelChoice`.
    """
    from codesign.fields.kernels import KernelChoice, choose_mlp_kernel, kernel_candidates, warm_up

    kernel, precision = tc.mlp_kernel, tc.mlp_precision
    long_run = (tc.max_seconds == 0 or tc.max_seconds >= SHORT_TRAINING_S) and (
        tc.steps == 0 or tc.steps >= SHORT_TRAINING_STEPS)
    if kernel != "auto" and precision != "auto":
        choice = KernelChoice(kernel, precision, "set in [train]")
    elif not long_run:
        choice = KernelChoice("eager" if kernel == "auto" else kernel, "float32" if precision == "auto" else precision,
                              f"auto: a training under {SHORT_TRAINING_S:.0f} s is not worth measuring")
    else:
        _load_mlp_kernel(field, kernel, precision, announce)
        return choose_mlp_kernel(field, candidates=kernel_candidates(field, kernel, precision), announce=announce)
    if choice.kernel == "fused":
        _load_mlp_kernel(field, "fused", choice.precision, announce)
    field.mlp_kernel, field.mlp_precision = choice.kernel, choice.precision
    if choice.kernel == "compiled":
        warm_up(field)
    return choice


def train_settings_from_config(tc: TrainCfg, seed: int, whole: bool) -> dict[str, Any]:
    """:func:`~codesign.optim.train.train_field`'s ``schedule``, ``sampling`` and ``losses`` from the ``[train]`` table
    ``tc`` (:class:`~codesign.config.TrainCfg`): its 0s mean "unset"; the distortion loss only for a whole scene."""
    from codesign.optim.train import LossSettings, RaySettings, TrainSchedule

    batch_rays, n_samples = tc.rays(whole)
    return dict(
        schedule=TrainSchedule(steps=tc.steps or None, max_seconds=tc.max_seconds or None, lr=tc.lr or None, seed=seed),
        sampling=RaySettings(batch_rays=batch_rays, n_samples=n_samples, n_importance=tc.n_importance,
                         pixel_jitter=tc.pixel_jitter, random_background=tc.random_background),
        losses=LossSettings(appearance_embedding=tc.appearance_embedding, depth_prior_weight=tc.depth_prior_weight,
                            distortion_weight=tc.distortion_weight if whole else 0.0,
                            sfm_depth_weight=tc.sfm_depth_weight if whole else 0.0),
    )


def train_base(scene: Scene, run: RunFolder | None, *, quiet: bool = False, views: ViewDataset | None = None,
               video_frames: int = 0) -> tuple[BaseModel, dict]:
    """Synthesise the object's views, train the base field, evaluate it on held-out views.

    Returns the model and flat metrics (``base.heldout.psnr`` ...; ``base.heldout.psnr_full`` and
    ``base.heldout.ssim`` over the whole image; ``base.scene_box.*``: the box and where it came from). With a
    run folder, the checkpoint goes to ``checkpoints/base.pt`` (training checkpoints to
    ``checkpoints/base_train.pt`` for ``--resume``), and ``video_frames`` > 0 renders that many frames along a
    smooth path through the training cameras (:func:`codesign.evaluation.camera_path`, aimed at the box's
    centre unless the views are NDC) to ``images/path.gif`` at the training resolution (``base.video``).
    """
    from codesign.evaluation import evaluate_views
    from codesign.optim.train import TrainOutput, train_field

    cfg = scene.cfg
    t0 = time.perf_counter()
    synthesised = views is None
    if views is None:
        v = cfg.views
        say(quiet, f"rendering {v.count} views of the object at {v.resolution[0]}x{v.resolution[1]}"
                   + (f" ({v.supersample}x{v.supersample} supersampled)" if v.supersample > 1 else ""))
        views = scene_views(scene, progress=not quiet)
    model = resolve_scene_model(cfg.train.scene_model, None if synthesised else views)
    views, composited = views_as_modelled(views, model, synthesised)
    train_set, test_set = split_views(views, cfg.views.heldout_every)
    t_views = time.perf_counter() - t0
    torch.manual_seed(cfg.scene.seed)
    aabb = views.aabb if views.aabb is not None else scene.aabb
    box_source = (views.aabb_source or "from the dataset") if views.aabb is not None else "from the mesh"
    scene_box = aabb
    if model.kind == "whole":
        aabb = model.box  # the field's box is the contraction box; the scene box stays in the metrics
        res = whole_scene_resolution(train_set, scene_box, aabb)
    else:
        res = finest_resolution(train_set, aabb)
    field = make_field(cfg.train.field, aabb, res, cfg.train.density_levels, model.contraction)
    field.finest_res = res
    tc = cfg.train
    train_metrics: dict = {}
    if tc.field == "fast":  # built before the training budget starts, and said so (a first run compiles it)
        from codesign.extensions import load_grid_ext, load_render_ext

        load_grid_ext(announce=lambda m: say(quiet, m))
        load_render_ext(announce=lambda m: say(quiet, m))
        train_metrics = choose_training_kernel(field, tc, announce=lambda m: say(quiet, m)).as_metrics()
    say(quiet, f"training the base field ({tc.field}) for {tc.max_seconds:.0f} s on {len(train_set)} views")
    if tc.depth_prior_weight > 0 and train_set.depths is None:
        raise InputError("train.depth_prior_weight > 0 needs views with depth maps (synthesised views have them; "
                         "this dataset has none)")
    if model.kind == "whole" and tc.sfm_depth_weight > 0 and train_set.sfm_depth is not None:
        train_metrics["train.sfm_depth_keypoints"] = int(train_set.sfm_depth.shape[0])
        say(quiet, f"depth at {train_set.sfm_depth.shape[0]} structure-from-motion keypoints of the training views "
                   f"(the capture's COLMAP model; DS-NeRF, train.sfm_depth_weight = {tc.sfm_depth_weight:g})")
    ckpt = run.file("checkpoints/base_train.pt") if run else None
    out = TrainOutput(checkpoint_path=ckpt, checkpoint_every=25, resume=bool(run and run.resumed and ckpt.exists()),
                      progress=not quiet)
    tr = train_field(field, train_set, **train_settings_from_config(tc, cfg.scene.seed, model.kind == "whole"), output=out)
    field.eval().requires_grad_(False)
    if tc.field == "fast":  # the kernel is a training choice: the trained field evaluates (and reloads) in float32
        field.mlp_kernel, field.mlp_precision = "eager", "float32"
    batch_rays, n_samples = tc.rays(model.kind == "whole")
    base = BaseModel(field, tc.field, tr.occupancy, n_samples, tc.n_importance, model.contraction)
    ev = evaluate_views(field, test_set, supersample=tc.eval_supersample, **tr.render_kwargs)["mean"]
    metrics = {
        "base.heldout.psnr": ev["psnr_object"], "base.heldout.psnr_full": ev["psnr_full"],
        "base.heldout.ssim": ev["ssim"], "base.heldout.lpips": ev.get("lpips"),
        "base.heldout.rays_per_pixel": tc.eval_supersample ** 2,
        "base.train.steps": tr.steps, "base.train.field": tc.field,
        "base.train.samples_per_s": tr.samples_per_s if tr.samples else None,
        "base.train.rays_per_s": tr.rays_per_s if tr.samples else None,
        "base.train.batch_rays": batch_rays, "base.train.n_samples": n_samples,  # as resolved for the scene model
        "timing.views_s": t_views, "timing.train_s": tr.elapsed,
        "base.heldout.views": len(test_set), "base.heldout.every": cfg.views.heldout_every,
        "base.train.views": len(train_set),
        "base.train.resolution": [int(train_set.images.shape[2]), int(train_set.images.shape[1])],
        "base.scene_box.min": [float(v) for v in scene_box[0]], "base.scene_box.max": [float(v) for v in scene_box[1]],
        "base.scene_box.source": box_source,
        "base.train.finest_res": res,
        **train_metrics,
    }
    if not synthesised:  # a capture: what the field modelled and why (scene files: always the object)
        metrics.update({f"base.{k}": v for k, v in model.as_metrics().items()})
        metrics["base.scene.composited_by_masks"] = composited
    if run is not None and video_frames > 0:
        from codesign.evaluation import write_path_video

        t_video = time.perf_counter()
        path = write_path_video(field, train_set, scene_box, run.file("images/path.gif"), video_frames, **tr.render_kwargs)
        metrics.update({"base.video": str(path.relative_to(run.path)), "base.video_frames": video_frames,
                        "timing.video_s": time.perf_counter() - t_video})
    if run is not None:
        save_base(run.file("checkpoints/base.pt"), base, aabb)
        write_json(run.file("train_history.json"), [h | h.get("extras", {}) for h in tr.history])
    return base, metrics
