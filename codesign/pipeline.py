"""The end-to-end pipeline behind the CLI (and the notebooks): scene → base NeRF → co-design → bake → check.

Every stage reads a frozen config (:mod:`codesign.config`), writes into a :class:`~codesign.runfolder.RunFolder`
atomically and marks itself done, so ``--resume`` skips finished stages and continues the unfinished one from
its checkpoint. Stages of ``codesign optimize``:

1. ``base``       synthesise views of the mesh, train the base field (or load ``--base``), evaluate held-out views;
2. ``before``     synthesise scene frames, load the estimator, score the unperturbed object on held-out frames;
3. ``codesign``   optimise the perturbation on the optimisation frames (checkpointed);
4. ``after``      score the perturbed object on held-out frames; size of the change (ΔE2000, L2); Wilcoxon;
5. ``bake``       bake Δ into the mesh's UV texture, render the baked mesh (pyrender) and score it;
6. ``crosscheck`` Mitsuba 3 renders of the original and baked mesh under several lights (optional);
7. ``sweep``      λ sweep for the Pareto front (``--sweep``);
8. the report.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor, nn

from codesign.config import (
    Config,
    config_to_dict,
    load_config,
    resolve_path,
)
from codesign.data.types import Frame, FrameSet, ViewDataset
from codesign.errors import InputError
from codesign.io import encode_png, load_checkpoint, save_checkpoint
from codesign.runfolder import RunFolder, write_json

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


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def _say(quiet: bool, msg: str) -> None:
    if not quiet:
        print(f"[codesign] {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------------ the scene


@dataclass
class Scene:
    """A loaded scene: its config, the textured mesh and the object's box."""

    cfg: Config
    mesh: Any  # trimesh.Trimesh
    aabb: Tensor
    mesh_path: str
    card_path: Path | None


def load_scene(scene: str | Path, overrides: dict | None = None, cli_paths: dict | None = None, *,
               need_estimator: bool = True) -> Scene:
    """Read a scene file, apply CLI overrides and load the mesh (paths: see :mod:`codesign.config`).

    Everything is validated here, before any output is written; ``need_estimator=False`` (``codesign train``,
    ``synth``) skips resolving the estimator card.
    """
    from codesign.data.procedural import load_mesh, mesh_aabb

    cli_paths = cli_paths or {}
    ov = {k: dict(v) for k, v in (overrides or {}).items()}
    if "mesh" in cli_paths:
        ov.setdefault("object", {})["mesh"] = cli_paths["mesh"]
    if "estimator" in cli_paths:
        ov.setdefault("estimator", {})["card"] = cli_paths["estimator"]
    cfg = load_config(scene, ov)
    base = cfg.base_dir
    spec = cfg.object.mesh
    if spec.startswith("procedural:"):
        mesh_path = spec
    else:
        mesh_path = str(resolve_path(spec, base, what="mesh", from_cli="mesh" in cli_paths))
    card = (resolve_path(cfg.estimator.card, base, what="estimator card", from_cli="estimator" in cli_paths)
            if need_estimator else None)
    try:
        mesh = load_mesh(mesh_path)
    except (FileNotFoundError, ValueError) as exc:
        raise InputError(str(exc)) from None
    return Scene(cfg=cfg, mesh=mesh, aabb=mesh_aabb(mesh), mesh_path=mesh_path, card_path=card)


def resolved_tables(scene: Scene) -> dict:
    """The config as written to ``config.toml``: paths resolved so the run can be repeated from anywhere."""
    tables = config_to_dict(scene.cfg)
    prefixed = lambda s: s.split(":", 1)[0] in ("procedural", "zoo", "shared")  # noqa: E731
    if not prefixed(scene.cfg.object.mesh):
        tables["object"]["mesh"] = scene.mesh_path
    if not prefixed(scene.cfg.estimator.card) and scene.card_path is not None:
        tables["estimator"]["card"] = str(scene.card_path)
    return tables


# ------------------------------------------------------------------------------------------- the base field

FIELD_KINDS = ("fast", "vanilla")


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


def scene_views(scene: Scene, *, progress: bool = False) -> ViewDataset:
    """The scene's synthesised training + held-out views of the object (``[views]`` of the scene file);
    ``progress``: a bar on stderr."""
    from codesign.data.synth import render_views

    v = scene.cfg.views
    return render_views(scene.mesh, count=v.count, resolution=v.resolution, fov_deg=v.fov_deg, distance=v.distance,
                        layout=v.layout, seed=scene.cfg.scene.seed, supersample=v.supersample, progress=progress)


def split_views(views: ViewDataset, every: int) -> tuple[ViewDataset, ViewDataset]:
    """Every ``every``-th view held out (LLFF's llffhold); the rest train."""
    n = len(views)
    test = [i for i in range(n) if i % every == 0]
    train = [i for i in range(n) if i % every != 0]
    return views.subset(train), views.subset(test)


def train_base(scene: Scene, run: RunFolder | None, *, quiet: bool = False, views: ViewDataset | None = None) -> tuple[BaseModel, dict]:
    """Synthesise the object's views, train the base field, evaluate it on held-out views.

    Returns the model and flat metrics (``base.heldout.psnr`` ...). With a run folder, the checkpoint goes
    to ``checkpoints/base.pt`` (training checkpoints to ``checkpoints/base_train.pt`` for ``--resume``).
    """
    from codesign.evaluation import evaluate_views
    from codesign.optim.train import train_field

    cfg = scene.cfg
    t0 = time.perf_counter()
    if views is None:
        v = cfg.views
        _say(quiet, f"rendering {v.count} views of the object at {v.resolution[0]}x{v.resolution[1]}"
                    + (f" ({v.supersample}x{v.supersample} supersampled)" if v.supersample > 1 else ""))
        views = scene_views(scene, progress=not quiet)
    train_set, test_set = split_views(views, cfg.views.heldout_every)
    t_views = time.perf_counter() - t0
    torch.manual_seed(cfg.scene.seed)
    aabb = views.aabb if views.aabb is not None else scene.aabb
    res = finest_resolution(train_set, aabb)
    field = make_field(cfg.train.field, aabb, res, cfg.train.density_levels)
    field.finest_res = res
    tc = cfg.train
    if tc.field == "fast":  # built before the training budget starts, and said so (a first run compiles it)
        from codesign.fields._ext import load_grid_ext

        load_grid_ext(announce=lambda m: _say(quiet, m))
    _say(quiet, f"training the base field ({tc.field}) for {tc.max_seconds:.0f} s on {len(train_set)} views")
    ckpt = run.file("checkpoints/base_train.pt") if run else None
    tr = train_field(
        field, train_set, steps=tc.steps or None, max_seconds=tc.max_seconds or None, batch_rays=tc.batch_rays,
        lr=tc.lr or None, seed=cfg.scene.seed, n_samples=tc.n_samples, n_importance=tc.n_importance,
        pixel_jitter=tc.pixel_jitter, random_background=tc.random_background, checkpoint_path=ckpt, checkpoint_every=25,
        resume=bool(run and run.resumed and ckpt.exists()), progress=not quiet,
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
    }
    if run is not None:
        save_base(run.file("checkpoints/base.pt"), base, aabb)
        write_json(run.file("train_history.json"), [h | h.get("extras", {}) for h in tr.history])
    return base, metrics


# ---------------------------------------------------------------------------------------------- the frames


def build_frames(scene: Scene) -> FrameSet:
    """Scene frames: synthesised from the mesh on background photos, or loaded from ``frames.path``; with
    ``frames.target_mask`` each frame's ``target`` is that texture region at the frame's pose."""
    from codesign.data.frames import load_frames, make_frames

    f = scene.cfg.frames
    if f.path:
        fs = load_frames(resolve_path(f.path, scene.cfg.base_dir, what="frames folder"))
    else:
        fs = make_frames(scene.mesh, train_backgrounds=list(f.train_backgrounds),
                         heldout_backgrounds=list(f.heldout_backgrounds), per_background=f.per_background,
                         resolution=f.resolution, fov_deg=f.fov_deg, distance=f.distance,
                         max_tilt_deg=f.max_tilt_deg, seed=scene.cfg.scene.seed, base_dir=scene.cfg.base_dir,
                         yaw_deg=f.yaw_deg)
    region = target_region(scene)
    if region is not None:
        fs = replace(fs, train=region.attach(fs.train), heldout=region.attach(fs.heldout))
    return fs


def views_matching_frames(scene: Scene, frames: list[Frame], quiet: bool = False) -> tuple[Scene, float]:
    """The scene with its training views enlarged, when ``views.match_frames`` and the frames resolve the
    object more finely than the views would; and the ratio (frames' sharpest pixels per metre at the object
    over the views'). Views are made square-pixel at ``views.distance``; frames at their object's depth."""
    v = scene.cfg.views
    view_fx = v.resolution[0] / (2.0 * math.tan(math.radians(v.fov_deg) / 2.0))
    view_ppm = view_fx / v.distance
    depths = [(f.K.fx, float(-f.obj2cam[2, 3])) for f in frames]
    frame_ppm = max((fx / z for fx, z in depths if z > 0), default=0.0)
    ratio = frame_ppm / view_ppm
    if not v.match_frames or ratio <= 1.0:
        return scene, ratio
    res = tuple(int(math.ceil(r * ratio / 8.0) * 8) for r in v.resolution)
    _say(quiet, f"views enlarged to {res[0]}x{res[1]}: the frames see the object {ratio:.2f}x sharper than "
                f"{v.resolution[0]}x{v.resolution[1]} views would (views.match_frames)")
    return replace(scene, cfg=replace(scene.cfg, views=replace(v, resolution=res))), ratio


_REGIONS: dict = {}


def target_region(scene: Scene):
    """The scene's :class:`~codesign.data.frames.TextureRegion` (``frames.target_mask``), or None.

    ``frames.target_mask`` is a UV-space mask image, or ``text:N``: the N largest words the scene's text detector
    finds on the mesh's texture (:mod:`codesign.data.text_target`; made once per process and scene).
    """
    spec = scene.cfg.frames.target_mask
    if not spec:
        return None
    key = (spec, str(scene.mesh_path), str(scene.card_path), str(scene.cfg.base_dir))
    if key in _REGIONS:
        return _REGIONS[key]
    from PIL import Image, UnidentifiedImageError

    from codesign.data.frames import TextureRegion

    if spec.startswith("text:"):
        try:
            words = int(spec.split(":", 1)[1])
            assert words >= 1
        except (ValueError, AssertionError):
            raise InputError(f"frames.target_mask = {spec!r}: use text:N with N >= 1 (the N largest words)") from None
        from codesign.data.procedural import mesh_texture
        from codesign.data.text_target import text_target_mask

        try:
            image, _ = text_target_mask(mesh_texture(scene.mesh), load_scene_estimator(scene), words=words)
        except ValueError as e:
            raise InputError(f"frames.target_mask = {spec!r}: {e}") from None
        name = spec
    else:
        path = resolve_path(spec, scene.cfg.base_dir, what="frames.target_mask image")
        if not path.is_file():
            raise InputError(f"frames.target_mask = {spec!r}: file not found at {path}")
        try:
            image = Image.open(path)
            image.load()
        except (UnidentifiedImageError, OSError) as e:
            raise InputError(f"frames.target_mask = {spec!r}: not a readable image ({e})") from None
        name = str(path)
    try:
        region = TextureRegion(scene.mesh, image, name=name)
    except ValueError as e:
        raise InputError(f"frames.target_mask: {e}") from None
    _REGIONS[key] = region
    return region


def load_scene_estimator(scene: Scene):
    from codesign.adapters.registry import load_estimator

    return load_estimator(scene.card_path, force=scene.cfg.estimator.force)


@torch.no_grad()
def render_composites(field_fn, frames: list[Frame], aabb: Tensor, rkw: dict, mode: str = "opacity") -> list:
    """Full (uncached) renders of the object into each frame: :class:`~codesign.render.composite.FrameRender` list."""
    from codesign.render.composite import render_frame

    return [render_frame(field_fn, f, aabb=aabb, renderer_kwargs=rkw, mode=mode) for f in frames]


@torch.no_grad()
def score_frames(estimator, images: Tensor, masks: Tensor, batch: int = 8,
                 silhouettes: Tensor | None = None) -> dict[str, np.ndarray]:
    """Per-frame ``success``, ``iou`` and ``mean_prob`` (:func:`codesign.metrics.task_scores`) of the estimator
    on composites (N, H, W, 3) against ``masks`` (what it should find), and ``prob``: an (N, H, W) picture of its
    outputs. ``silhouettes`` (N, H, W; default ``masks``) locate the object for estimators that crop around it."""
    from codesign.metrics import output_image, task_scores
    from codesign.objectives import boxes_from_masks

    rows: dict[str, list] = {"success": [], "iou": [], "mean_prob": [], "prob": []}
    h, w = images.shape[1:3]
    for i in range(0, images.shape[0], batch):
        x = images[i : i + batch].permute(0, 3, 1, 2).float()
        if getattr(estimator, "crops", False):
            sil = (masks if silhouettes is None else silhouettes)[i : i + batch]
            out = estimator.predict(x, boxes=boxes_from_masks(sil.float())[0])
        elif hasattr(estimator, "predict"):
            out = estimator.predict(x)
        else:  # a plain callable: (B, 3, H, W) images -> (B, H, W) probabilities
            from codesign.adapters.preprocessing import TaskOutput, safe_log

            p = estimator(x)
            out = TaskOutput("segmentation", p, safe_log(p))
        sc = task_scores(out, masks[i : i + batch].to(out.prob.device, torch.float32))
        for k in ("success", "iou", "mean_prob"):
            rows[k].append(sc[k].cpu())
        rows["prob"].append(torch.stack([output_image(out, j, h, w).cpu() for j in range(x.shape[0])]))
    res = {k: torch.cat(v).numpy() for k, v in rows.items() if k != "prob"}
    res["prob"] = torch.cat(rows["prob"])
    return res


def paired_score(scores: dict[str, np.ndarray], task: str) -> np.ndarray:
    """The per-frame score the Wilcoxon test pairs: IoU (segmentation, detection) or target probability."""
    return scores["mean_prob"] if task == "classification" else scores["iou"]


@torch.no_grad()
def change_size(before: Tensor, after: Tensor, masks: Tensor) -> dict[str, float]:
    """Size of the change on object pixels (N, H, W, 3 composites; masks N, H, W): ΔE2000 and RGB L2."""
    from codesign.colour import delta_e2000_rgb

    sel = masks > 0.5
    if not bool(sel.any()):
        raise InputError("no object pixels in the held-out frames' masks; cannot measure the change")
    de = delta_e2000_rgb(before.double(), after.double())[sel].float()
    l2 = (after - before).norm(dim=-1)[sel]
    q = torch.quantile(de, torch.tensor([0.5, 0.95]))
    return {
        "change.delta_e2000.mean": float(de.mean()), "change.delta_e2000.median": float(q[0]),
        "change.delta_e2000.p95": float(q[1]), "change.delta_e2000.max": float(de.max()),
        "change.delta_e2000.share_above_2_3": float((de > 2.3).float().mean()),
        "change.rgb_l2.mean": float(l2.mean()),
    }


def _save_images(run: RunFolder, tag: str, frames: list[Frame], images: Tensor, probs: Tensor) -> None:
    from codesign.io import atomic_write_bytes

    for i, f in enumerate(frames):
        name = f"{i:02d}"
        atomic_write_bytes(run.file(f"images/heldout_{name}_{tag}.png"), encode_png(images[i]))
        p = probs[i][..., None].expand(*probs[i].shape, 3)
        atomic_write_bytes(run.file(f"images/heldout_{name}_prob_{tag}.png"), encode_png(p))


# ---------------------------------------------------------------------------------------------- co-design


def _task_loss(kind: str, task: str, fp_weight: float = 1.0) -> Callable[[Tensor, Tensor], Tensor]:
    from codesign.objectives import TASK_LOSSES, default_loss, task_loss

    kind = default_loss(task) if kind == "auto" else kind
    if kind not in TASK_LOSSES[task]:
        raise InputError(f"optimize.loss = {kind!r} does not apply to a {task} estimator; use one of "
                         f"{', '.join(TASK_LOSSES[task])} (or 'auto')")
    kw = {"fp_weight": fp_weight} if kind == "bce" else {}
    return lambda out, target: task_loss(kind, out, target, **kw)


def make_perturbation(scene: Scene, aabb: Tensor) -> nn.Module:
    from codesign.fields.perturbation import PerturbationField

    o = scene.cfg.optimize
    kw = {"mode": o.mode, "coarse_to_fine": o.coarse_to_fine}
    if o.linf > 0:
        kw["max_change"] = o.linf
    return PerturbationField(aabb, **kw)


def make_budget(scene: Scene, lam: float | None = None):
    from codesign.optim.constraints import Budget, DeltaE2000Budget, PerturbationNorm, PrintGamutPenalty, TotalVariation

    o = scene.cfg.optimize
    lam = o.lam if lam is None else lam
    terms: dict[str, Any] = {}
    if lam > 0:
        terms["norm"] = PerturbationNorm(weight=lam, reduce=o.norm_reduce)
    if o.delta_e_weight > 0:
        terms["delta_e"] = DeltaE2000Budget(weight=o.delta_e_weight, max_mean=o.delta_e_max or None,
                                            max_pixel=o.delta_e_pixel_max or None)
    if o.tv_weight > 0:
        terms["tv"] = TotalVariation(weight=o.tv_weight, on="grid")
    if o.palette_weight > 0:
        terms["gamut"] = PrintGamutPenalty(weight=o.palette_weight)
    return Budget(**terms)


def _target_fn(scene: Scene):
    """``frame -> (H, W)`` the scene's target region at the frame's pose (for jittered poses), or None."""
    region = target_region(scene)
    return None if region is None else (lambda f: region(f.K, f.obj2cam))


class _CheckpointEvery:
    """Co-design callback: checkpoint every ``every`` steps or ``seconds`` of wall time, whichever comes first."""

    def __init__(self, fn: Callable[[int, float], None], every: int, seconds: float) -> None:
        self.fn, self.every, self.seconds = fn, every, seconds
        self.last = time.perf_counter()

    def on_step(self, s) -> None:
        now = time.perf_counter()
        if (s.step + 1) % self.every == 0 or now - self.last >= self.seconds:
            self.fn(s.step + 1, s.elapsed)
            self.last = now


class _Progress:
    def __init__(self, total: int, quiet: bool) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(total=total, desc="co-design", disable=quiet, leave=False, file=sys.stderr)

    def on_step(self, s) -> None:
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{s.loss:.3f}", iou=f"{s.extras.get('train_iou', float('nan')):.2f}")

    def on_end(self, s) -> None:
        self.bar.close()


def optimise_perturbation(
    scene: Scene, base: BaseModel, aabb: Tensor, frames: list[Frame], estimator, *, run: RunFolder | None = None,
    lam: float | None = None, tag: str = "perturbation", quiet: bool = False, steps: int | None = None,
    heldout: list[Frame] = (),
) -> tuple[nn.Module, dict, list[dict]]:
    """Optimise a fresh zero-initialised perturbation on ``frames``; returns (perturbation, metrics, history).

    With a run folder the perturbation, Adam's state, the step, the elapsed time and the history are
    checkpointed atomically (every 10 steps or 20 s), and a resumed run continues where it stopped.
    """
    from codesign.optim.loop import codesign_loop
    from codesign.optim.eot import LightJitter
    from codesign.optim.problem import CodesignObjective, PhotometricJitter

    o = scene.cfg.optimize
    seed = scene.cfg.scene.seed
    torch.manual_seed(seed)
    pert = make_perturbation(scene, aabb)
    total = steps or o.steps
    start, opt_state, past_s, history, n_variants = 0, None, 0.0, [], 0
    ckpt = run.file(f"checkpoints/{tag}.pt") if run else None
    if run is not None and run.resumed and ckpt.exists():
        st = load_checkpoint(ckpt)
        pert.load_state_dict(st["perturbation"])
        start, opt_state = int(st["step"]), st["optimizer"] or None
        n_variants = int(st.get("variants", 0))
        past_s, history = float(st.get("elapsed_s", 0.0)), list(st.get("history", []))
        _say(quiet, f"resuming co-design at step {start}/{total}")
    t0 = time.perf_counter()
    if start < total:
        objective = CodesignObjective(
            perturbation=pert, base=base.field, frames=frames, estimator=estimator, task_loss=_task_loss(o.loss, getattr(estimator, "task", "segmentation"), o.fp_weight),
            budget=make_budget(scene, lam), aabb=aabb, renderer_kwargs=base.renderer_kwargs(), composite=o.composite,
            use_cache=o.use_cache, batch_frames=o.batch_frames, jitter_variants=o.jitter_variants,
            pose_jitter_deg=o.pose_jitter_deg, pose_jitter_m=o.pose_jitter_m,
            photometric=PhotometricJitter(o.brightness, o.contrast, o.white_balance, o.noise_std),
            rays_per_step=o.rays_per_step, seed=seed, heldout=heldout, lighting=LightJitter(p=o.light_jitter),
            target_fn=_target_fn(scene), crop_scale=o.crop_scale,
        )
        n_variants = len(objective.variants)
    t_prep = time.perf_counter() - t0
    holder: dict = {"history": history}

    def save(step: int, elapsed: float) -> None:
        if ckpt is not None:
            save_checkpoint(ckpt, {"perturbation": pert.state_dict(), "step": step, "elapsed_s": past_s + elapsed,
                                   "variants": n_variants,
                                   "history": holder["history"] + holder.get("live", []),
                                   "optimizer": holder["opt"].state_dict() if "opt" in holder else {}})

    callbacks: list = [_Progress(total - start, quiet), _Record(holder)]
    if getattr(pert, "coarse_to_fine", False):
        callbacks.insert(0, _SetProgress(pert))
    if ckpt is not None:
        callbacks.append(_CheckpointEvery(save, every=10, seconds=20.0))
    skipped, stopped, elapsed = 0, "steps", 0.0
    if start < total:
        res = codesign_loop(pert.parameters(), objective, steps=total, lr=o.lr, callbacks=callbacks,
                            max_seconds=o.max_seconds, seed=seed, start_step=start, optimizer_state=opt_state,
                            on_optimizer=lambda opt: holder.__setitem__("opt", opt))
        history = history + res.history
        start, skipped, stopped, elapsed = res.steps_done, res.skipped_steps, res.stopped, res.elapsed_s
        holder["history"], holder["live"] = history, []
        save(start, elapsed)
    pert.eval().requires_grad_(False)
    metrics = {"timing.optimize_s": past_s + elapsed, "timing.optimize_prep_s": t_prep, "optimize.steps": start,
               "optimize.skipped_steps": skipped, "optimize.stopped": stopped, "optimize.variants": n_variants}
    return pert, metrics, history


class _Record:
    """Keeps the steps of the current run so a checkpoint can carry the history so far."""

    def __init__(self, holder: dict) -> None:
        self.holder = holder
        holder.setdefault("live", [])

    def on_step(self, s) -> None:
        self.holder["live"].append({"step": s.step, "loss": s.loss, "elapsed_s": s.elapsed, **dict(s.extras)})


class _SetProgress:
    """Coarse-to-fine Δ: opens the perturbation's finer levels as the run progresses (a schedule callback)."""

    def __init__(self, pert) -> None:
        self.pert = pert

    def on_step(self, s) -> None:
        self.pert.set_progress(s.progress)


# ------------------------------------------------------------------------------------------ optimize command


def _frames_tensors(frames: list[Frame]) -> tuple[Tensor, Tensor]:
    """(backgrounds (N, H, W, 3), object silhouettes (N, H, W)): where the change is measured."""
    return torch.stack([f.background for f in frames]), torch.stack([f.mask for f in frames])


def _targets(frames: list[Frame]) -> Tensor:
    """(N, H, W) what the estimator should find in each frame (its target region, else the silhouette)."""
    return torch.stack([f.task_target for f in frames])


def heldout_scores(scene: Scene, base: BaseModel, aabb: Tensor, frames: list[Frame], estimator,
                   field_fn=None) -> tuple[Tensor, dict]:
    """Render (uncached) the object with ``field_fn`` (default: the base field) into held-out frames and score."""
    mode = scene.cfg.optimize.composite
    renders = render_composites(field_fn or base.field, frames, aabb, base.renderer_kwargs(), mode)
    images = torch.stack([r.image for r in renders])
    return images, score_frames(estimator, images, _targets(frames), silhouettes=_frames_tensors(frames)[1])


def _wilcoxon(after: np.ndarray, before: np.ndarray) -> float | None:
    from scipy.stats import wilcoxon

    d = after - before
    if len(d) < 2 or np.allclose(d, 0):
        return None
    return float(wilcoxon(after, before).pvalue)


def _stage_base(scene: Scene, run: RunFolder, base_checkpoint: Path | None, quiet: bool) -> tuple[BaseModel, Tensor]:
    ckpt = run.file("checkpoints/base.pt")
    if base_checkpoint is not None:
        base, aabb = load_base(base_checkpoint)
        run.update_metrics({"base.checkpoint": str(Path(base_checkpoint).resolve())})
        return base, aabb
    if run.stage_done("base") and ckpt.exists():
        return load_base(ckpt)
    base, metrics = train_base(scene, run, quiet=quiet)
    run.update_metrics(metrics)
    run.mark_stage("base")
    _say(quiet, f"base field: held-out object PSNR {metrics['base.heldout.psnr']:.2f} dB")
    return base, base.field.aabb if hasattr(base.field, "aabb") else scene.aabb


def run_optimize(
    scene_path: str | Path, *, out: str | Path, base_checkpoint: Path | None = None, sweep: bool = False,
    resume: bool = False, force: bool = False, quiet: bool = False, overrides: dict | None = None,
    cli_paths: dict | None = None,
) -> Path:
    """``codesign optimize``: every stage (module doc); returns the report's path."""
    t_all = time.perf_counter()
    # Validate everything (scene, mesh, estimator, frames) before touching --out.
    scene = load_scene(scene_path, overrides, cli_paths)
    estimator = load_scene_estimator(scene)
    _task_loss(scene.cfg.optimize.loss, getattr(estimator, "task", "segmentation"))  # a loss the estimator's task cannot take: say so now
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
        from codesign.pose import refine_frame_poses

        _say(quiet, f"refining the object pose of {len(frames.train) + len(frames.heldout)} frames")
        pose_kw = dict(aabb=aabb, steps=cfg.optimize.refine_object_pose_steps, seed=cfg.scene.seed, progress=not quiet)
        refined_train, pose_train = refine_frame_poses(base.field, frames.train, **pose_kw)
        refined_heldout, pose_heldout = refine_frame_poses(base.field, frames.heldout, **pose_kw)
        frames = replace(frames, train=refined_train, heldout=refined_heldout)
        run.update_metrics({**{f"pose.train.{k}": v for k, v in pose_train.items()},
                            **{f"pose.heldout.{k}": v for k, v in pose_heldout.items()}})
    if hasattr(estimator, "parity") and estimator.parity is not None:
        run.update_metrics({"estimator.onnx_parity_max_abs": estimator.parity})
    train_frames = frames.train[: cfg.optimize.max_train_frames or None]
    _say(quiet, f"{len(train_frames)} optimisation frames, {len(frames.heldout)} held-out frames")

    # Before: the unperturbed base render in the held-out frames.
    before_img, before = heldout_scores(scene, base, aabb, frames.heldout, estimator)
    bgs, masks = _frames_tensors(frames.heldout)
    run.update_metrics({"heldout.before.iou": float(before["iou"].mean()),
                        "heldout.before.mean_prob": float(before["mean_prob"].mean()),
                        "heldout.before.success_rate": float(before["success"].mean()),
                        "heldout.frames": len(frames.heldout),
                        "estimator.task": getattr(estimator, "task", "segmentation")})
    _save_images(run, "before", frames.heldout, before_img, before["prob"])
    _say(quiet, f"held-out before: success rate {before['success'].mean():.3f}, IoU {before['iou'].mean():.3f}")

    # Co-design.
    pert, metrics, history = optimise_perturbation(scene, base, aabb, train_frames, estimator, run=run, quiet=quiet,
                                                   heldout=frames.heldout)
    run.update_metrics(metrics)
    write_json(run.file("history.json"), history)

    # After.
    from codesign.fields.perturbation import PerturbedField

    perturbed = PerturbedField(base.field, pert)
    task = getattr(estimator, "task", "segmentation")
    after_img, after = heldout_scores(scene, base, aabb, frames.heldout, estimator, perturbed)
    change = change_size(before_img, after_img, masks)
    run.update_metrics({
        "heldout.after.iou": float(after["iou"].mean()), "heldout.after.mean_prob": float(after["mean_prob"].mean()),
        "heldout.after.success_rate": float(after["success"].mean()),
        "heldout.per_frame.before_iou": before["iou"].tolist(), "heldout.per_frame.after_iou": after["iou"].tolist(),
        "heldout.per_frame.before_success": before["success"].tolist(),
        "heldout.per_frame.after_success": after["success"].tolist(),
        "heldout.per_frame.before_mean_prob": before["mean_prob"].tolist(),
        "heldout.per_frame.after_mean_prob": after["mean_prob"].tolist(),
        "heldout.wilcoxon_p": _wilcoxon(paired_score(after, task), paired_score(before, task)),
        **change,
    })
    _save_images(run, "after", frames.heldout, after_img, after["prob"])
    _say(quiet, f"held-out after: success rate {after['success'].mean():.3f}, IoU {after['iou'].mean():.3f}; "
                f"mean ΔE2000 {change['change.delta_e2000.mean']:.2f}")

    # Bake into the texture, check the baked mesh.
    baked_mesh = _stage_bake(scene, run, pert, perturbed, base, aabb, frames.heldout, estimator, after_img, quiet)

    # Mitsuba cross-check.
    if cfg.crosscheck.enabled:
        _stage_crosscheck(scene, run, baked_mesh, frames.heldout, estimator,
                          nerf_gain=float(after["iou"].mean() - before["iou"].mean()), base=base, aabb=aabb,
                          quiet=quiet)

    if sweep:
        _stage_sweep(scene, run, base, aabb, train_frames, frames.heldout, estimator, before_img, quiet)

    run.update_metrics({"timing.total_s": time.perf_counter() - t_all})
    from codesign.report import write_report

    write_report(run.path)
    final = run.complete()
    return final / "report.html"


def _stage_crosscheck(scene: Scene, run: RunFolder, baked_mesh, frames: list[Frame], estimator, *, nerf_gain: float,
                      base: BaseModel | None = None, aabb: Tensor | None = None, quiet: bool = False,
                      spp: int | None = None) -> dict:
    """Mitsuba renders of the original and the baked texture under each light; transfer ratio; fidelity."""
    from codesign.data.procedural import mesh_texture

    try:
        from codesign.crosscheck import compare
        from codesign.crosscheck.mitsuba import available_variant

        variant = available_variant()
    except ImportError as exc:  # the mitsuba extra is not installed
        run.update_metrics({"crosscheck_skipped": str(exc)})
        return {}
    cc = scene.cfg.crosscheck
    sel = frames[: cc.max_frames] if cc.max_frames else frames
    t0 = time.perf_counter()
    _say(quiet, f"Mitsuba cross-check ({variant}): {len(sel)} frames x {len(cc.lights)} lights")
    tex_before = mesh_texture(scene.mesh)
    tex_after = mesh_texture(baked_mesh)
    m = compare.crosscheck(sel, scene.mesh, tex_before, tex_after, estimator, lights=cc.lights, spp=spp or cc.spp,
                           nerf_gain=nerf_gain, out_dir=run.file("images/mitsuba"), seed=scene.cfg.scene.seed,
                           progress=not quiet)
    flat = {f"crosscheck.{k}" if not k.startswith("crosscheck.") else k: v for k, v in m.items()}
    flat["timing.crosscheck_s"] = time.perf_counter() - t0
    flat["crosscheck.variant"] = variant
    if base is not None and aabb is not None:
        flat.update(_fidelity(scene, base, aabb, sel, spp or cc.spp, progress=not quiet))
    run.update_metrics(flat)
    return flat


@torch.no_grad()
def _fidelity(scene: Scene, base: BaseModel, aabb: Tensor, frames: list[Frame], spp: int, aa: int = 4,
              progress: bool = False) -> dict:
    """Mitsuba render of the original mesh under the training light vs the base NeRF render of the same frame.

    Both are pixel integrals: Mitsuba's box filter averages its ``spp`` samples over each pixel, so the NeRF is
    rendered with ``aa x aa`` rays per pixel and averaged in linear light (premultiplied).  One ray through the
    pixel centre point-samples a field fitted at the training views' (finer) footprint and aliases: that
    figure is kept as ``psnr_point``.
    """
    from dataclasses import replace

    from codesign.colour import linear_to_srgb, srgb_to_linear
    from codesign.crosscheck.compare import fidelity
    from codesign.crosscheck.mitsuba import mitsuba_scene, render
    from codesign.data.procedural import mesh_texture
    from codesign.geometry.camera import Intrinsics

    def nerf(f: Frame, s: int) -> tuple[Tensor, Tensor]:
        K = f.K
        Ks = Intrinsics(fx=K.fx * s, fy=K.fy * s, cx=K.cx * s, cy=K.cy * s, width=K.width * s, height=K.height * s)
        hs, ws = K.height * s, K.width * s
        fs = f if s == 1 else replace(f, K=Ks, background=torch.zeros(hs, ws, 3), mask=torch.zeros(hs, ws))
        fr = render_composites(base.field, [fs], aabb, base.renderer_kwargs(), "opacity")[0]
        rgb, a = torch.zeros(hs, ws, 3), torch.zeros(hs, ws)
        if not fr.empty:
            rgb[fr.box.slices] = fr.rgb
            a[fr.box.slices] = fr.opacity
        if s == 1:
            return rgb, a
        lin = srgb_to_linear((rgb / a.clamp_min(1e-6)[..., None]).clamp(0.0, 1.0)) * a[..., None]
        lin = lin.reshape(K.height, s, K.width, s, 3).mean((1, 3))
        a = a.reshape(K.height, s, K.width, s).mean((1, 3))
        return linear_to_srgb((lin / a.clamp_min(1e-6)[..., None]).clamp(0.0, 1.0)) * a[..., None], a

    from codesign.progress import bar

    rows = []
    for f in bar(frames[:4], desc="Mitsuba fidelity", unit="frame", enabled=progress):
        rgb, alpha = render(mitsuba_scene(scene.mesh, mesh_texture(scene.mesh), f.K, f.obj2cam,
                                          light="uniform", spp=spp), spp=spp)
        mi_prem, mi_a = torch.as_tensor(rgb) * torch.as_tensor(alpha)[..., None], torch.as_tensor(alpha)
        # Both premultiplied on black; compared where both call the pixel object.
        nerf_rgb, nerf_a = nerf(f, aa)
        row = fidelity(mi_prem, mi_a, nerf_rgb, (nerf_a > 0.5).float())
        point_rgb, point_a = nerf(f, 1)
        row["psnr_point"] = fidelity(mi_prem, mi_a, point_rgb, (point_a > 0.5).float())["psnr"]
        rows.append(row)
    keys = rows[0].keys() if rows else []
    out = {f"crosscheck.fidelity.{k}": float(np.mean([r[k] for r in rows])) for k in keys}
    out["crosscheck.fidelity.nerf_rays_per_pixel"] = aa * aa
    return out


# --------------------------------------------------------------------------------------- the other commands


def _source_dataset(source: Path, scene_overrides: dict | None, cli_paths: dict | None, quiet: bool):
    """``codesign train``'s input: a scene file, a transforms.json (or its folder), or an LLFF folder."""
    from codesign.config import config_from_dict

    source = Path(source)
    if source.suffix == ".toml":
        scene = load_scene(source, scene_overrides, cli_paths, need_estimator=False)
        return scene, None
    if source.is_dir() and (source / "poses_bounds.npy").exists():
        from codesign.data.llff import load_llff

        ds = load_llff(source, split="all")
    elif source.name.endswith(".json") or (source.is_dir() and (source / "transforms.json").exists()):
        from codesign.data.blender import load_transforms

        ds = load_transforms(source if source.suffix == ".json" else source / "transforms.json")
    else:
        raise InputError(f"{source}: not a scene file (.toml), a transforms.json dataset or an LLFF folder (poses_bounds.npy)")
    cfg = config_from_dict({k: v for k, v in (scene_overrides or {}).items()}, source="")
    aabb = ds.aabb if ds.aabb is not None else torch.tensor([[-1.0, -1, -1], [1.0, 1, 1]])
    return Scene(cfg=cfg, mesh=None, aabb=aabb, mesh_path="", card_path=Path()), ds


def run_train(source: str | Path, *, out: str | Path, resume: bool = False, force: bool = False, quiet: bool = False,
              overrides: dict | None = None, cli_paths: dict | None = None) -> Path:
    """``codesign train``: base field on a scene's synthesised views or a dataset; writes metrics.json."""
    scene, ds = _source_dataset(Path(source), overrides, cli_paths, quiet)
    run = RunFolder.open(out, force=force, resume=resume)
    tables = resolved_tables(scene) if scene.mesh is not None else config_to_dict(scene.cfg)
    run.write_config(tables)
    if ds is not None:  # a dataset, not a scene: rerun with `codesign train DATASET` (run.json keeps the path)
        run.mark_stage("dataset", str(Path(source).resolve()))
    base, metrics = train_base(scene, run, quiet=quiet, views=ds)
    flat = {k.removeprefix("base."): v for k, v in metrics.items()}  # codesign train: heldout.psnr, train.steps, ...
    run.update_metrics(flat | {"base.checkpoint": str(run.final / "checkpoints" / "base.pt")})
    run.mark_stage("base")
    final = run.complete()
    _say(quiet, f"held-out PSNR {flat['heldout.psnr']:.2f} dB (object), {flat['heldout.psnr_full']:.2f} dB (full)")
    return final / "metrics.json"


def run_evaluate(run_dir: str | Path, *, video: bool = False, quiet: bool = False) -> Path:
    """``codesign evaluate``: re-score a run's base field on its held-out views (and render an orbit GIF)."""
    import json
    import tomllib

    from codesign.evaluation import evaluate_views, orbit_poses, write_orbit_gif

    run_dir = Path(run_dir)
    cfg_path, ckpt = run_dir / "config.toml", run_dir / "checkpoints" / "base.pt"
    if not cfg_path.exists() or not ckpt.exists():
        raise InputError(f"{run_dir} is not a completed codesign run (needs config.toml and checkpoints/base.pt)")
    tables = tomllib.loads(cfg_path.read_text())
    base, aabb = load_base(ckpt)
    run_state = json.loads((run_dir / "run.json").read_text()) if (run_dir / "run.json").exists() else {}
    dataset = run_state.get("stages", {}).get("dataset")
    if dataset:
        scene, ds = _source_dataset(Path(dataset), None, None, quiet)
    else:
        mesh = tables["object"]["mesh"]
        trusted = None if mesh.split(":", 1)[0] in ("procedural", "shared") else {"mesh": mesh}  # written by us
        scene = load_scene(cfg_path, cli_paths=trusted, need_estimator=False)
        ds = scene_views(scene, progress=not quiet)
    _, test_set = split_views(ds, scene.cfg.views.heldout_every)
    rkw = {"aabb": aabb, "near": 0.0, "far": 1e6, **base.renderer_kwargs()}
    ev = evaluate_views(base.field, test_set, supersample=scene.cfg.train.eval_supersample, **rkw)["mean"]
    from codesign.runfolder import _jsonable

    m = json.loads((run_dir / "metrics.json").read_text()) if (run_dir / "metrics.json").exists() else {}
    m.setdefault("evaluate", {}).update({k: _jsonable(v) for k, v in ev.items() if not isinstance(v, (list, dict))})
    if video:
        centre = aabb.mean(dim=0)
        radius = float(torch.linalg.norm(test_set.c2w[0, :3, 3] - centre))
        path = write_orbit_gif(base.field, test_set.intrinsics[0], orbit_poses(centre, radius), run_dir / "images" / "orbit.gif",
                               background=torch.tensor(test_set.background), **rkw)
        m["evaluate"]["orbit"] = str(path)
    write_json(run_dir / "metrics.json", m)
    return run_dir / "metrics.json"


def run_crosscheck(run_dir: str | Path, *, spp: int | None = None, quiet: bool = False) -> Path:
    """``codesign crosscheck``: (re)run the Mitsuba cross-check of a completed optimize run."""
    import json

    from codesign.data.procedural import load_mesh

    run_dir = Path(run_dir)
    mfile, cfg_path = run_dir / "metrics.json", run_dir / "config.toml"
    baked = run_dir / "texture" / "baked.obj"
    if not (mfile.exists() and cfg_path.exists() and baked.exists()):
        raise InputError(f"{run_dir} is not a completed codesign optimize run (needs metrics.json, config.toml, texture/baked.obj)")
    import tomllib

    tables = tomllib.loads(cfg_path.read_text())
    cli = {k: v for k, v in (("mesh", tables["object"]["mesh"]), ("estimator", tables["estimator"]["card"]))
           if not v.split(":", 1)[0] in ("procedural", "zoo", "shared")}
    scene = load_scene(cfg_path, cli_paths=cli)
    m = json.loads(mfile.read_text())
    gain = float(m["heldout"]["after"]["iou"]) - float(m["heldout"]["before"]["iou"])
    run = RunFolder(run_dir, run_dir, resumed=True)
    frames = build_frames(scene)
    estimator = load_scene_estimator(scene)
    base, aabb = load_base(run_dir / "checkpoints" / "base.pt")
    _stage_crosscheck(scene, run, load_mesh(str(baked)), frames.heldout, estimator, nerf_gain=gain, base=base,
                      aabb=aabb, quiet=quiet, spp=spp)
    from codesign.report import write_report

    write_report(run_dir)
    return mfile


def run_synth(scene_path: str | Path, *, out: str | Path, force: bool = False, overrides: dict | None = None,
              cli_paths: dict | None = None, quiet: bool = False) -> Path:
    """``codesign synth``: the scene's views as a transforms.json dataset and its frames as frames.json."""
    from codesign.data.blender import write_transforms
    from codesign.data.frames import save_frames

    scene = load_scene(scene_path, overrides, cli_paths, need_estimator=False)
    run = RunFolder.open(out, force=force)
    ds = scene_views(scene, progress=not quiet)
    path = write_transforms(ds, run.path / "views")
    save_frames(build_frames(scene), run.path / "frames")
    run.write_config(resolved_tables(scene))
    final = run.complete()
    return final / "views" / Path(path).name


def _stage_bake(scene: Scene, run: RunFolder, pert, perturbed, base: BaseModel, aabb: Tensor, frames: list[Frame],
                estimator, after_img: Tensor, quiet: bool):
    """Bake Δ into the UV texture; render the baked mesh in the held-out frames; compare and score."""
    from codesign.bake import bake_check, bake_texture, export_textured_mesh, mesh_texture
    from codesign.data.procedural import load_mesh
    from codesign.data.synth import render_mesh
    from codesign.io import atomic_write_bytes

    t0 = time.perf_counter()
    tex_before = mesh_texture(scene.mesh)
    # The perturbation is smooth: evaluate it on at most a 1024² texel grid and upsample bilinearly.
    size = min(1024, max(tex_before.size))
    tex = bake_texture(pert.delta_rgb, scene.mesh, texture_size=size, progress=not quiet)
    atomic_write_bytes(run.file("texture/texture_before.png"), encode_png(tex_before.convert("RGB")))
    obj = export_textured_mesh(scene.mesh, tex, run.path / "texture", name="baked")
    atomic_write_bytes(run.file("texture/texture.png"), encode_png(tex))
    baked = load_mesh(str(obj))
    from codesign.progress import bar

    checks = []
    for f in bar(frames[:4], desc="bake: check vs NeRF", unit="frame", enabled=not quiet):
        try:
            checks.append(bake_check(baked, perturbed, f.K, f.obj2cam, aabb=aabb, renderer_kwargs=base.renderer_kwargs(),
                                     supersample=scene.cfg.views.supersample))
        except ValueError:  # the base NeRF sees nothing of the object in this frame (an untrained field)
            continue
    if not checks:
        checks = [{"psnr": float("nan"), "mask_iou": 0.0}]
    imgs, orig = [], []
    for f in bar(frames, desc="bake: render baked mesh", unit="frame", enabled=not quiet):
        rgb, mask, _ = render_mesh(baked, f.K, f.obj2cam)
        m = mask[..., None]
        imgs.append(rgb * m + (1 - m) * f.background)
        orig.append(f.image if f.image is not None else f.background)
    images = torch.stack(imgs)
    sil = _frames_tensors(frames)[1]
    scores = score_frames(estimator, images, _targets(frames), silhouettes=sil)
    mesh_before = score_frames(estimator, torch.stack(orig), _targets(frames), silhouettes=sil)
    _save_images(run, "baked", frames, images, scores["prob"])
    metrics = {
        "bake.psnr_vs_nerf": float(np.mean([c["psnr"] for c in checks])),
        "bake.psnr_vs_nerf_min": float(np.min([c["psnr"] for c in checks])),
        "bake.mask_iou_vs_nerf": float(np.mean([c["mask_iou"] for c in checks])),
        "bake.heldout.before.iou": float(mesh_before["iou"].mean()),
        "bake.heldout.after.iou": float(scores["iou"].mean()),
        "bake.heldout.after.mean_prob": float(scores["mean_prob"].mean()),
        "bake.heldout.before.success_rate": float(mesh_before["success"].mean()),
        "bake.heldout.after.success_rate": float(scores["success"].mean()),
        "bake.texture_eval_size": size,
        "bake.mesh": str(run.final / "texture" / obj.name),
        "timing.bake_s": time.perf_counter() - t0,
    }
    run.update_metrics(metrics)
    _say(quiet, f"baked texture: PSNR vs perturbed NeRF {metrics['bake.psnr_vs_nerf']:.1f} dB; held-out IoU on "
                f"baked-mesh renders {metrics['bake.heldout.before.iou']:.3f} → {metrics['bake.heldout.after.iou']:.3f}")
    return baked


def _stage_sweep(scene: Scene, run: RunFolder, base: BaseModel, aabb: Tensor, train_frames: list[Frame],
                 heldout: list[Frame], estimator, before_img: Tensor, quiet: bool) -> list[dict]:
    """λ sweep: one co-design run per λ; held-out IoU against mean ΔE2000 (the Pareto front)."""
    from codesign.fields.perturbation import PerturbedField

    lams = scene.cfg.optimize.lambdas or (0.0, 0.03, 0.1, 0.3, 1.0, 3.0)
    # λ is the only budget in the sweep (the ΔE hinge is off), so the front shows λ's own trade-off.
    sweep_scene = replace(scene, cfg=replace(scene.cfg, optimize=replace(scene.cfg.optimize, delta_e_weight=0.0)))
    _, masks = _frames_tensors(heldout)
    rows = []
    for lam in lams:
        _say(quiet, f"sweep: λ = {lam:g}")
        pert, m, _ = optimise_perturbation(sweep_scene, base, aabb, train_frames, estimator, lam=lam, quiet=quiet,
                                           heldout=heldout)
        img, sc = heldout_scores(scene, base, aabb, heldout, estimator, PerturbedField(base.field, pert))
        ch = change_size(before_img, img, masks)
        rows.append({"lam": lam, "iou_after": float(sc["iou"].mean()), "mean_prob_after": float(sc["mean_prob"].mean()),
                     "success_rate_after": float(sc["success"].mean()),
                     "delta_e_mean": ch["change.delta_e2000.mean"], "delta_e_p95": ch["change.delta_e2000.p95"],
                     "optimize_s": m["timing.optimize_s"]})
    write_json(run.file("sweep.json"), rows)
    run.update_metrics({"sweep": rows})
    return rows
