"""The base field: the frozen NeRF of the object that co-design perturbs.

* :func:`make_field` builds a fresh field (``fast``: multi-resolution grid, or ``vanilla``: seed 002's MLP), its
  finest grid level from :func:`finest_resolution` (what the views can resolve);
* :class:`BaseModel` is a trained field with the sampling it was trained with;
* :func:`save_base` / :func:`load_base` write and read its checkpoint (``checkpoints/base.pt``, the format of
  ``codesign train`` and ``optimize --base``);
* :func:`train_base` trains one on the scene's views (:func:`split_views`: every n-th view held out) and scores
  it on the held-out views. The resumable stage around it is :mod:`codesign.stages.base`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from codesign.data.types import ViewDataset
from codesign.errors import InputError
from codesign.io import load_checkpoint, save_checkpoint
from codesign.progress import say
from codesign.runfolder import RunFolder, write_json
from codesign.scene import Scene, scene_views

__all__ = [
    "FIELD_KINDS",
    "BaseModel",
    "finest_resolution",
    "make_field",
    "save_base",
    "load_base",
    "split_views",
    "train_base",
]

FIELD_KINDS = ("fast", "vanilla")


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def finest_resolution(views: ViewDataset, aabb: Tensor) -> int:
    """Finest grid resolution the views support: one cell per finest pixel footprint on the object."""
    from codesign.fields import finest_grid_resolution

    centre = aabb.mean(dim=0)
    half = float((aabb[1] - aabb[0]).norm()) / 2
    dist = float((views.c2w[:, :3, 3] - centre).norm(dim=-1).min()) - half
    fx = max(K.fx for K in views.intrinsics)
    return finest_grid_resolution(aabb, fx, max(dist, 1e-3), max_res=512)


def make_field(kind: str, aabb: Tensor, finest_res: int = 128, density_levels: int = 0) -> nn.Module:
    """A fresh base field: ``fast`` (multi-resolution grid + tiny MLPs) or ``vanilla`` (seed 002's MLP).

    ``finest_res`` (fast field): the finest grid level, from :func:`finest_resolution` ("field capacity follows
    the data"); a 2^19-entry table per level keeps the optimiser's per-step cost low on a CPU.
    ``density_levels`` (fast field): coarsest levels feeding the density, 0 = all (see ``GridField``).
    """
    from codesign.fields import GridField, NerfMLP

    if kind == "fast":
        field = GridField(aabb=aabb, finest_res=max(int(finest_res), 17), log2_table_size=19,
                          density_levels=int(density_levels) or None)
        field.finest_res = int(finest_res)  # what save_base records, so load_base rebuilds the same grid
        return field
    if kind == "vanilla":
        return NerfMLP(aabb=aabb)
    raise InputError(f"train.field must be one of {FIELD_KINDS}, got {kind!r}")


@dataclass
class BaseModel:
    """A trained base field with what it takes to render it as in training."""

    field: nn.Module
    kind: str
    occupancy: Any
    n_samples: int
    n_importance: int

    def renderer_kwargs(self) -> dict:
        """Keyword arguments for :func:`codesign.render.renderer.render_rays` (AABB and bounds come separately)."""
        return {"n_samples": self.n_samples, "n_importance": self.n_importance, "occupancy": self.occupancy}


def _base_state(base: BaseModel, aabb: Tensor) -> dict:
    st = {"kind": base.kind, "field": base.field.state_dict(), "aabb": aabb, "n_samples": base.n_samples,
          "n_importance": base.n_importance, "finest_res": int(getattr(base.field, "finest_res", 128)),
          "density_levels": int(getattr(base.field, "density_levels", 0))}
    if base.occupancy is not None:
        st["occupancy"] = base.occupancy.state_dict()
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
    field = make_field(st["kind"], aabb, int(st.get("finest_res", 128)), int(st.get("density_levels", 0)))
    try:
        field.load_state_dict(st["field"])
    except RuntimeError as exc:
        raise InputError(f"{path}: the field's weights do not fit a {st['kind']} field ({_first_line(exc)})") from None
    field.eval().requires_grad_(False)
    occ = None
    if "occupancy" in st:
        occ = OccupancyGrid(st["occupancy"]["aabb"], int(st["occupancy"]["density"].shape[0]))
        occ.load_state_dict(st["occupancy"])
    return BaseModel(field, st["kind"], occ, int(st.get("n_samples", 64)), int(st.get("n_importance", 0))), aabb


def split_views(views: ViewDataset, every: int) -> tuple[ViewDataset, ViewDataset]:
    """Every ``every``-th view held out (LLFF's llffhold); the rest train."""
    n = len(views)
    test = [i for i in range(n) if i % every == 0]
    train = [i for i in range(n) if i % every != 0]
    return views.subset(train), views.subset(test)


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
    from codesign.optim.train import train_field

    cfg = scene.cfg
    t0 = time.perf_counter()
    if views is None:
        v = cfg.views
        say(quiet, f"rendering {v.count} views of the object at {v.resolution[0]}x{v.resolution[1]}"
                   + (f" ({v.supersample}x{v.supersample} supersampled)" if v.supersample > 1 else ""))
        views = scene_views(scene, progress=not quiet)
    train_set, test_set = split_views(views, cfg.views.heldout_every)
    t_views = time.perf_counter() - t0
    torch.manual_seed(cfg.scene.seed)
    aabb = views.aabb if views.aabb is not None else scene.aabb
    box_source = (views.aabb_source or "from the dataset") if views.aabb is not None else "from the mesh"
    res = finest_resolution(train_set, aabb)
    field = make_field(cfg.train.field, aabb, res, cfg.train.density_levels)
    field.finest_res = res
    tc = cfg.train
    if tc.field == "fast":  # built before the training budget starts, and said so (a first run compiles it)
        from codesign.fields._ext import load_grid_ext

        load_grid_ext(announce=lambda m: say(quiet, m))
    say(quiet, f"training the base field ({tc.field}) for {tc.max_seconds:.0f} s on {len(train_set)} views")
    if tc.depth_prior_weight > 0 and train_set.depths is None:
        raise InputError("train.depth_prior_weight > 0 needs views with depth maps (synthesised views have them; "
                         "this dataset has none)")
    ckpt = run.file("checkpoints/base_train.pt") if run else None
    tr = train_field(
        field, train_set, steps=tc.steps or None, max_seconds=tc.max_seconds or None, batch_rays=tc.batch_rays,
        lr=tc.lr or None, seed=cfg.scene.seed, n_samples=tc.n_samples, n_importance=tc.n_importance,
        pixel_jitter=tc.pixel_jitter, random_background=tc.random_background, checkpoint_path=ckpt, checkpoint_every=25,
        resume=bool(run and run.resumed and ckpt.exists()), progress=not quiet,
        appearance_embedding=tc.appearance_embedding, depth_prior_weight=tc.depth_prior_weight,
    )
    field.eval().requires_grad_(False)
    base = BaseModel(field, tc.field, tr.occupancy, tc.n_samples, tc.n_importance)
    ev = evaluate_views(field, test_set, supersample=tc.eval_supersample, **tr.render_kwargs)["mean"]
    metrics = {
        "base.heldout.psnr": ev["psnr_object"], "base.heldout.psnr_full": ev["psnr_full"],
        "base.heldout.ssim": ev["ssim"], "base.heldout.lpips": ev.get("lpips"),
        "base.heldout.rays_per_pixel": tc.eval_supersample ** 2,
        "base.train.steps": tr.steps, "base.train.field": tc.field,
        "base.train.samples_per_s": tr.samples_per_s if tr.samples else None,
        "base.train.rays_per_s": tr.steps * tc.batch_rays / max(tr.elapsed, 1e-9),
        "timing.views_s": t_views, "timing.train_s": tr.elapsed,
        "base.heldout.views": len(test_set), "base.heldout.every": cfg.views.heldout_every,
        "base.train.views": len(train_set),
        "base.train.resolution": [int(train_set.images.shape[2]), int(train_set.images.shape[1])],
        "base.scene_box.min": [float(v) for v in aabb[0]], "base.scene_box.max": [float(v) for v in aabb[1]],
        "base.scene_box.source": box_source,
    }
    if run is not None and video_frames > 0:
        from codesign.evaluation import camera_path, write_orbit_gif

        t_video = time.perf_counter()
        target = None if views.ndc else aabb.mean(dim=0)  # an object / scene capture: aim at the box's centre
        path = write_orbit_gif(field, train_set.intrinsics[0], camera_path(train_set.c2w, video_frames, look_at=target),
                               run.file("images/path.gif"), **tr.render_kwargs)
        metrics.update({"base.video": str(path.relative_to(run.path)), "base.video_frames": video_frames,
                        "timing.video_s": time.perf_counter() - t_video})
    if run is not None:
        save_base(run.file("checkpoints/base.pt"), base, aabb)
        write_json(run.file("train_history.json"), [h | h.get("extras", {}) for h in tr.history])
    return base, metrics
