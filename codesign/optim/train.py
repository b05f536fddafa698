"""Train a base radiance field on posed views (the only base-field training loop).

Modes, chosen by the data:

* **object-only** (``dataset.masks`` given): the field models the object alone. Predictions are composited
  over the dataset's background colour, ``C = Σ w c + (1 - Σ w) c_bg``, and the opacity ``Σ w`` is supervised
  by the mask (BCE or L2); the background is never modelled.
* **whole scene in its box** (no masks, a field without contraction): the AABB (``dataset.aabb``, else the
  field's ``aabb``) bounds the samples, like instant-ngp's ``aabb_scale``; the same background colour fills
  what the box leaves empty.
* **whole, unbounded scene** (a field built with a ``contraction``, e.g. ``GridField(contraction="linf")``):
  the field's ``aabb`` is the contraction box (:mod:`codesign.render.contraction`); rays are sampled from the
  camera out to 100 box sides, linear inside the box and linear in disparity beyond, every
  ray is drawn (none misses), the occupancy grid lives in contracted space, and every ray is composited over a
  random colour during training (the target is the pixel itself), so whatever the field leaves transparent
  costs colour error: the background is the scene, never a constant colour.
* **NDC** (``dataset.ndc``, forward-facing LLFF): rays are mapped to NDC (near plane 1) and sampled on
  t ∈ [0, 1]; no AABB and no occupancy grid.

Adam on the field (and on ``extra_param_groups``, e.g. the pose plug-in's per-camera se(3) deltas, each with
its own lr); all learning rates decay exponentially by ``lr_decay`` over the run. One ``seed`` drives ray
batches, stratified jitter, density noise and occupancy updates, so a run is reproducible on CPU, and a run
resumed from a checkpoint (field, optimiser, occupancy, generator and step) continues bit for bit.

Example:
    >>> # result = train_field(GridField(aabb=ds.aabb), ds, TrainSchedule(max_seconds=180))
    >>> # out = render_image(result.field, K, c2w, RenderSettings(**result.render_kwargs))
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field as dc_field, fields, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Literal, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.profiler import record_function

from codesign.data.types import ViewDataset
from codesign.errors import InputError, first_line
from codesign.geometry.camera import pixel_rays
from codesign.geometry.rays import ndc_rays
from codesign.geometry.rays import ray_aabb
from codesign.io import load_checkpoint, save_checkpoint
from codesign.optim.callbacks import StepSnapshot, call_end
from codesign.optim.priors import AppearanceTransform, DepthPriorLoss, keypoint_depth_loss
from codesign.render.contraction import FAR_BOX_SIDES, distortion_loss, sampler_coordinate
from codesign.render.occupancy import OccupancyGrid
from codesign.render.renderer import RenderSettings, render_rays

__all__ = ["TrainResult", "train_field", "dataset_rays", "TrainSchedule", "RaySettings", "OccupancySettings",
           "LossSettings", "TrainHooks", "TrainOutput", "train_settings"]

# Opacity is clamped into [ε, 1-ε] inside the BCE so log(0) never occurs for fully empty / opaque rays.
_BCE_EPS = 1e-5
# PSNR of a perfect batch would be +inf; the MSE is floored at this value (PSNR 100 dB) for logging.
_MSE_FLOOR = 1e-10


@dataclass(frozen=True)
class TrainSchedule:
    """When :func:`train_field` stops, its optimiser and its seed."""

    steps: int | None = None
    """Optimiser steps (give this or ``max_seconds`` or both); progress is the larger of the two fractions."""
    max_seconds: float | None = None
    """Seconds of training (callbacks excluded)."""
    lr: float | None = None
    """Field learning rate; ``None``: the field's ``default_lr``, else 1e-2 (grid fields; NeRF's MLP wants 5e-4)."""
    lr_decay: float = 0.1
    """Factor every learning rate reaches at the end (exponential schedule)."""
    adam_betas: tuple[float, float] = (0.9, 0.99)
    """Adam's betas."""
    adam_eps: float = 1e-15
    """Adam's epsilon."""
    seed: int = 0
    """Seeds every random choice of the run (not the field's initialisation: seed that yourself)."""


@dataclass(frozen=True)
class RaySettings:
    """How :func:`train_field` draws and samples its rays."""

    batch_rays: int = 4096
    """Rays per step, drawn uniformly over all pixels of all views."""
    n_samples: int = 64
    """Coarse (stratified) samples per ray."""
    n_importance: int = 0
    """Fine samples per ray (hierarchical sampling from the coarse weights, same field)."""
    raw_noise_std: float = 0.0
    """NeRF's density noise (seed 002 uses 1.0 for its MLP)."""
    pixel_jitter: bool = False
    """Cast each ray through a uniformly random point of its pixel instead of the centre. The field then fits
    every point of a pixel to that pixel's value, i.e. it learns the views blurred by the pixel box (render it
    with one ray per pixel; supersampling blurs again), at the price of noisier targets (default scene, 1500
    steps: 27.1 dB with it on 4 x 4 anti-aliased views, 28.1 dB for centre rays on point-sampled views; centre
    rays on those views were not run). The offset moves the ideal pinhole's ray (exact without lens distortion;
    with it, second order in the distortion over one pixel)."""
    random_background: bool = False
    """Object-only mode (masks): composite every ray over a random colour, and the target pixel over the same
    colour (``rgb + (1 - mask) (bg' - bg)``: exact for binary and coverage masks), so a wrong opacity always
    costs colour error (over the dataset's black, a dark rim can be half transparent for free)."""


@dataclass(frozen=True)
class OccupancySettings:
    """:func:`train_field`'s occupancy grid (EMA-updated from ``field.density``, a quarter of its cells per update)."""

    enabled: bool = True
    """Use an occupancy grid (never in NDC mode)."""
    resolution: int = 64
    """Cells per axis."""
    warmup: int = 16
    """Steps before the first update (and before the grid skips samples)."""
    every: int = 8
    """Steps between updates."""
    decay: float = 0.6
    """Decay per update of a cell's running max: instant-ngp's 0.95 is made for tens of thousands of steps; in a
    CPU run of a few hundred steps it carves nothing, 0.6 does."""


@dataclass(frozen=True)
class LossSettings:
    """The terms :func:`train_field` adds to the colour loss (0 / ``False``: off)."""

    mask_loss_weight: float = 0.1
    """Weight of the opacity-vs-mask binary cross-entropy (object-only mode)."""
    appearance_embedding: bool = False
    """Give every training image its own affine colour transform (:class:`~codesign.optim.priors.AppearanceTransform`,
    NeRF-W's per-image appearance: ``(I + A_i) c + b_i`` on the object's colour, the background left alone;
    zero-initialised, trained at ``lr`` and centred over the images after every step, so the field's own
    colours are the images' mean appearance), for views whose exposure or light differs image to image; its
    penalty is weighted 1e-2 (toy ball, 16 views at 0.65-1.1x brightness: 0, 1e-3, 1e-2 fit the training views at
    33.2 / 33.2 / 33.1 dB and a held-out view at the mean brightness at 25.4 / 25.4 / 25.7 dB; 26.9 and 25.1 dB
    without transforms). The result's ``appearance`` holds the transforms; the field renders without them."""
    depth_prior_weight: float = 0.0
    """Weight of the scale- and shift-invariant depth loss (:class:`~codesign.optim.priors.DepthPriorLoss`: the
    rendered z-depth against the dataset's depth maps, one least-squares scale and shift per image and batch, on
    pixels with depth and, with masks, on the object); needs ``dataset.depths``."""
    distortion_weight: float = 0.0
    """Weight of mip-NeRF 360's distortion loss (:func:`codesign.render.contraction.distortion_loss`, in the
    sampler's normalised ray coordinate) on the last pass's weights; a contracted (whole-scene) field only."""
    sfm_depth_weight: float = 0.0
    """Weight of DS-NeRF's keypoint depth loss (:func:`~codesign.optim.priors.keypoint_depth_loss`) on the pixels
    where a training view saw a structure-from-motion point (``dataset.sfm_depth``, a capture's COLMAP model):
    each step adds ``batch_rays // 4`` such rays to the batch. A contracted (whole-scene) field only; ignored
    without ``sfm_depth``."""


@dataclass(frozen=True)
class TrainHooks:
    """What :func:`train_field` calls and trains besides the field."""

    callbacks: Sequence[Any] = ()
    """Objects with ``on_step(StepSnapshot)`` (and optionally ``on_end``)."""
    extra_losses: Sequence[Callable[[dict[str, Tensor], dict[str, Tensor]], Tensor]] = ()
    """Callables ``(batch, outputs) -> scalar`` added to the loss. ``batch`` has ``rgb``, ``view_idx``,
    ``pixels``, ``origins``, ``dirs`` (after ``ray_transform``) and ``mask``/``depth`` when the dataset has them;
    ``outputs`` is :func:`render_rays`'s dict plus ``zdepth``."""
    extra_param_groups: Sequence[dict[str, Any]] = ()
    """Adam parameter groups trained alongside (dicts with ``params``, ``lr`` and optionally their ``lr_decay``)."""
    ray_transform: nn.Module | Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor]] | None = None
    """``(view_idx (B,), origins (B, 3), dirs (B, 3)) -> (origins, dirs)``, applied to every batch before
    rendering (pose refinement); if it is an ``nn.Module`` its state is checkpointed."""


@dataclass(frozen=True)
class TrainOutput:
    """:func:`train_field`'s checkpoints, progress bar and history."""

    checkpoint_path: str | Path | None = None
    """Where to write atomic checkpoints (``None``: none)."""
    checkpoint_every: int = 1000
    """Steps between checkpoints (one is also written at the end), and at least :data:`CHECKPOINT_SPACING` times
    the last write's duration, so that large checkpoints on a slow disk cannot take over the run (a whole-scene
    field's is 69 MB, due every 25 steps at ~12 steps a second; this machine's page cache absorbed that)."""
    resume: bool = False
    """Continue from ``checkpoint_path`` if it exists."""
    progress: bool = True
    """Show a tqdm bar."""
    log_every: int = 50
    """Steps between the history's snapshots."""


CHECKPOINT_SPACING = 10.0
"""A checkpoint is written no sooner after the last than this many times that write's duration (its wall time
stays under ~10 % of the run's)."""

_GROUPS = {"schedule": TrainSchedule, "sampling": RaySettings, "occupancy": OccupancySettings, "losses": LossSettings,
           "hooks": TrainHooks, "output": TrainOutput}
_FLAT = {(("occupancy" if f.name == "enabled" else f"occupancy_{f.name}") if g == "occupancy" else f.name): (g, f.name)
         for g, cls in _GROUPS.items() for f in fields(cls)}


def train_settings(**flat: Any) -> dict[str, Any]:
    """:func:`train_field`'s settings keywords from flat names: each a settings field (``batch_rays=256``,
    ``seed=1``, ``callbacks=...``), the occupancy grid's as ``occupancy`` (``enabled``) and ``occupancy_<field>``;
    for callers that pass training keywords through (:func:`codesign.pose.joint.train_joint`)."""
    grouped: dict[str, dict[str, Any]] = {}
    for key, value in flat.items():
        if key not in _FLAT:
            raise TypeError(f"train_settings: unknown training keyword {key!r}")
        group, name = _FLAT[key]
        grouped.setdefault(group, {})[name] = value
    return {group: _GROUPS[group](**kw) for group, kw in grouped.items()}


@dataclass
class TrainResult:
    """Outcome of :func:`train_field`.

    Attributes:
        field: the trained field (same object that was passed in).
        steps: optimiser steps taken in total (including those before a resume).
        elapsed: training seconds (callbacks excluded).
        loss, psnr: last step's loss and batch PSNR.
        history: list of snapshot dicts every ``log_every`` steps.
        occupancy: the occupancy grid (``None`` when disabled).
        stopped_by: ``"steps"`` or ``"time"``.
        samples: field evaluations (ray samples, forward + backward) in the steps of this call (not those before
            a resume); ``samples_per_s``: the same per training second of this call; ``rays_per_s``: rays drawn
            (keypoint rays included) per training second of this call.
        render_kwargs: :class:`~codesign.render.renderer.RenderSettings` keywords that reproduce the training
            renders (near, far, aabb, samples, occupancy, background, ndc).
        appearance: the per-image colour transforms (:class:`~codesign.optim.priors.AppearanceTransform`) with
            ``appearance_embedding``, else ``None``.
    """

    field: nn.Module
    steps: int
    elapsed: float
    loss: float
    psnr: float
    history: list[dict[str, Any]]
    occupancy: OccupancyGrid | None
    stopped_by: Literal["steps", "time"]
    render_kwargs: dict[str, Any] = dc_field(default_factory=dict)
    samples: int = 0
    samples_per_s: float = 0.0
    rays_per_s: float = 0.0
    appearance: nn.Module | None = None


def dataset_rays(dataset: ViewDataset) -> dict[str, Tensor]:
    """All pixel rays of a dataset, flattened: origins, dirs, rgb, view index, pixel (u, v), mask, depth."""
    if dataset.images.ndim != 4 or dataset.images.shape[-1] != 3:
        raise ValueError(f"dataset.images must be (N, H, W, 3), got {tuple(dataset.images.shape)}")
    N, H, W, _ = dataset.images.shape
    if len(dataset.intrinsics) != N or dataset.c2w.shape != (N, 4, 4):
        raise ValueError(f"dataset has {N} images but {len(dataset.intrinsics)} intrinsics and c2w {tuple(dataset.c2w.shape)}")
    os_, ds_ = [], []
    for K, c2w in zip(dataset.intrinsics, dataset.c2w):
        if (K.width, K.height) != (W, H):
            raise ValueError(f"intrinsics {K.width}x{K.height} do not match the images' {W}x{H}")
        o, d = pixel_rays(K, c2w.to(torch.float32))
        os_.append(o.reshape(-1, 3))
        ds_.append(d.reshape(-1, 3))
    vv, uu = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    pix = torch.stack([uu, vv], -1).reshape(-1, 2).repeat(N, 1)
    out = {
        "origins": torch.cat(os_),
        "dirs": torch.cat(ds_),
        "rgb": dataset.images.reshape(-1, 3).to(torch.float32),
        "view_idx": torch.arange(N).repeat_interleave(H * W),
        "pixels": pix,
    }
    if dataset.masks is not None:
        out["mask"] = dataset.masks.reshape(-1).to(torch.float32)
    if dataset.depths is not None:
        out["depth"] = dataset.depths.reshape(-1).to(torch.float32)
    if dataset.near_far is not None:
        out["near_far"] = dataset.near_far.to(torch.float32).repeat_interleave(H * W, dim=0)
    return out


def _rng_state(gen: torch.Generator) -> dict[str, Tensor]:
    return {"generator": gen.get_state(), "torch": torch.get_rng_state()}


def _prepare_kernels(field: nn.Module) -> None:
    """Load (building if needed) the C++ kernels ``field`` will call, before any timer starts."""
    from codesign.fields.grid import GridEncoding

    on_cpu = all(p.device.type == "cpu" for p in field.parameters())
    if on_cpu and any(isinstance(m, GridEncoding) and m.backend in ("auto", "cpp") for m in field.modules()):
        from codesign.extensions import load_grid_ext, load_render_ext

        load_grid_ext()
        load_render_ext()


def train_field(
    field: nn.Module,
    dataset: ViewDataset,
    schedule: TrainSchedule = TrainSchedule(),
    *,
    sampling: RaySettings = RaySettings(),
    occupancy: OccupancySettings = OccupancySettings(),
    losses: LossSettings = LossSettings(),
    hooks: TrainHooks = TrainHooks(),
    output: TrainOutput = TrainOutput(),
) -> TrainResult:
    """Fit ``field`` to ``dataset``; stop after ``schedule.steps`` optimiser steps or ``schedule.max_seconds``.

    Args:
        field: ``nn.Module`` with ``forward(x, d) -> (sigma, rgb)``, ``density(x)`` and ``aabb``.
        dataset: training views (see module doc for the modes); rays are bounded by the per-view
            ``dataset.near_far`` or [0, ∞) clipped to the AABB.
        schedule: stopping rule (at least one of steps and seconds), optimiser and seed.
        sampling, occupancy, losses, hooks, output: see :class:`RaySettings`, :class:`OccupancySettings`,
            :class:`LossSettings`, :class:`TrainHooks`, :class:`TrainOutput` (:func:`train_settings` builds them
            from flat keywords).
    """
    steps, max_seconds = schedule.steps, schedule.max_seconds
    if steps is None and max_seconds is None:
        raise ValueError("train_field needs steps or max_seconds (or both) to know when to stop")
    if steps is not None and steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if sampling.batch_rays < 1:
        raise ValueError(f"batch_rays must be >= 1, got {sampling.batch_rays}")
    if not 0.0 < schedule.lr_decay <= 1.0:
        raise ValueError(f"lr_decay must be in (0, 1], got {schedule.lr_decay}")
    if output.resume and output.checkpoint_path is None:
        raise ValueError("resume=True needs a checkpoint_path")
    if not (losses.distortion_weight >= 0 and losses.depth_prior_weight >= 0 and losses.sfm_depth_weight >= 0):
        raise ValueError(f"distortion_weight, depth_prior_weight and sfm_depth_weight must be >= 0, got {losses}")
    if losses.depth_prior_weight > 0 and dataset.depths is None:
        raise ValueError("train_field: depth_prior_weight > 0 needs depth maps (the dataset has none)")
    params = list(field.parameters())
    if not params:
        raise ValueError("train_field: the field has no parameters to train")
    device = params[0].device
    lr = float(schedule.lr if schedule.lr is not None else getattr(field, "default_lr", 1e-2))

    rays = {k: v.to(device) for k, v in dataset_rays(dataset).items()}
    P = rays["origins"].shape[0]
    view_axes = dataset.c2w[:, :3, 2].to(device=device, dtype=torch.float32)  # camera +z per view (world)
    has_mask = "mask" in rays
    background = torch.tensor(dataset.background, dtype=torch.float32, device=device)
    contraction = getattr(field, "contraction", None)
    contraction_box = None
    if contraction is not None and dataset.ndc:
        raise ValueError("train_field: a contracted (whole-scene) field cannot train on NDC (forward-facing) views")
    ray_near, use_occ = 0.0, occupancy.enabled and not dataset.ndc
    if dataset.ndc:
        aabb, ray_far = None, 1.0
    elif contraction is not None:  # the whole scene, contracted: no box to clip to, no ray misses
        contraction_box = torch.as_tensor(field.aabb, dtype=torch.float32, device=device)
        aabb, ray_far = None, FAR_BOX_SIDES * float((contraction_box[1] - contraction_box[0]).max())
    else:
        aabb = dataset.aabb if dataset.aabb is not None else getattr(field, "aabb", None)
        if aabb is None:
            raise ValueError("train_field: neither dataset.aabb nor field.aabb is set; give the scene's box")
        aabb = torch.as_tensor(aabb, dtype=torch.float32, device=device)
        ray_far = 1e6
        # A ray that misses the box shows the background whatever the field is: no learning signal. Such rays
        # are not drawn (on object scenes that is most pixels: 70-85% of the default scene's views).
        _, _, hit = ray_aabb(rays["origins"], rays["dirs"], aabb)
        if bool(hit.any()) and not bool(hit.all()):
            rays = {k: v[hit] for k, v in rays.items()}
            P = rays["origins"].shape[0]
    use_distortion = contraction_box is not None and losses.distortion_weight > 0
    kp_index = kp_depth = None  # DS-NeRF: rays through the SfM keypoints and their depths (whole scene only)
    if contraction_box is not None and losses.sfm_depth_weight > 0 and dataset.sfm_depth is not None and len(dataset.sfm_depth):
        kp = dataset.sfm_depth.to(device)
        H, W = dataset.images.shape[1:3]
        kp_index = kp[:, 0].long() * (H * W) + kp[:, 2].long() * W + kp[:, 1].long()
        kp_depth = kp[:, 3].float()
    n_kp = sampling.batch_rays // 4 if kp_index is not None else 0
    want_samples = use_distortion or n_kp > 0
    step_render = RenderSettings(near=ray_near, far=ray_far, aabb=aabb, n_samples=sampling.n_samples,
                                 n_importance=sampling.n_importance, raw_noise_std=sampling.raw_noise_std,
                                 contraction_box=contraction_box)  # early termination at the default 1e-4
    if use_occ and contraction is not None:
        grid = OccupancyGrid(contraction_box, occupancy.resolution, decay=occupancy.decay,
                             contraction=contraction).to(device)
    else:
        grid = OccupancyGrid(aabb, occupancy.resolution, decay=occupancy.decay).to(device) if use_occ else None
    if sampling.pixel_jitter:
        # Per view: the camera's forward axis and how an unnormalised ray direction (camera z = -1) moves per
        # pixel along u and v.
        c2w_f = dataset.c2w.to(device=device, dtype=torch.float32)
        fx = torch.tensor([K.fx for K in dataset.intrinsics], device=device, dtype=torch.float32)[:, None]
        fy = torch.tensor([K.fy for K in dataset.intrinsics], device=device, dtype=torch.float32)[:, None]
        jit_fwd, jit_du, jit_dv = -c2w_f[:, :3, 2], c2w_f[:, :3, 0] / fx, -c2w_f[:, :3, 1] / fy

    groups = [{"params": params, "lr": lr, "name": "field"}]
    appearance = AppearanceTransform(len(dataset)).to(device) if losses.appearance_embedding else None
    if appearance is not None:
        groups.append({"params": list(appearance.parameters()), "lr": lr, "name": "appearance"})
    depth_prior = DepthPriorLoss(losses.depth_prior_weight) if losses.depth_prior_weight > 0 else None
    for g in hooks.extra_param_groups:
        if "params" not in g:
            raise ValueError("each extra_param_groups entry must be a dict with 'params' (and usually 'lr')")
        groups.append(dict(g, params=list(g["params"])))
    # The fused kernel is several times faster on large tables (grid fields); it needs floating-point
    # parameters on a device that has it, else the per-tensor implementation is used.
    fused = all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for g in groups for p in g["params"])
    opt = torch.optim.Adam(groups, lr=lr, betas=schedule.adam_betas, eps=schedule.adam_eps, fused=fused)
    base_lrs = [g["lr"] for g in opt.param_groups]

    gen = torch.Generator(device=device).manual_seed(int(schedule.seed))
    start, elapsed, history = 0, 0.0, []
    ray_transform, checkpoint_path = hooks.ray_transform, output.checkpoint_path
    modules = {"field": field, "ray_transform": ray_transform if isinstance(ray_transform, nn.Module) else None,
               "appearance": appearance}

    def state(step_done: int) -> dict[str, Any]:
        st = {k: m.state_dict() for k, m in modules.items() if m is not None}
        st.update(optimizer=opt.state_dict(), step=step_done, elapsed=elapsed, history=history, rng=_rng_state(gen))
        if grid is not None:
            st["occupancy"] = grid.state_dict()
        return st

    if output.resume and checkpoint_path is not None and Path(checkpoint_path).is_file():
        ck = load_checkpoint(checkpoint_path, map_location=device)
        for k, m in modules.items():
            if m is not None:
                if k not in ck:
                    raise ValueError(f"checkpoint {checkpoint_path} has no '{k}' state but this run has a {k}")
                m.load_state_dict(ck[k])
        try:
            opt.load_state_dict(ck["optimizer"])
        except ValueError as exc:  # e.g. a checkpoint from before the fine grid levels got a table of their own
            raise InputError(f"{checkpoint_path}: its optimiser state does not fit this field's parameters "
                             f"({first_line(exc)}); it was written by another version of the field: start the "
                             "training again without resuming") from None
        if grid is not None and "occupancy" in ck:
            grid.load_state_dict(ck["occupancy"])
        gen.set_state(ck["rng"]["generator"])
        torch.set_rng_state(ck["rng"]["torch"])
        start, elapsed, history = int(ck["step"]), float(ck["elapsed"]), list(ck["history"])

    try:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, initial=start, disable=not output.progress, desc="train field", leave=False)
    except ImportError:  # tqdm is a core dependency; this only guards stripped installs.
        bar = None

    # What a step draws per ray: everything for the depth prior and the hooks' losses (which see the batch and
    # the camera z-depth), else only what the step itself reads.
    wants_all = depth_prior is not None or bool(hooks.extra_losses)
    step_rays = rays if wants_all else {k: v for k, v in rays.items() if k not in ("pixels", "depth")}
    step = start
    occupied = grid.occupied_fraction if grid is not None else 1.0
    n_samples_done = n_rays_done = 0
    elapsed_start = elapsed
    last: StepSnapshot | None = None
    loss_v, psnr_v = float("nan"), float("nan")
    stopped_by: Literal["steps", "time"] = "steps"
    saved_at, save_cost = 0.0, 0.0  # when the last checkpoint was written and how long it took
    _prepare_kernels(field)  # a first-use compile must not eat the training budget
    field.train()
    while True:
        frac_steps = step / steps if steps is not None else 0.0
        frac_time = elapsed / max_seconds if max_seconds is not None else 0.0
        if steps is not None and step >= steps:
            stopped_by = "steps"
            break
        if max_seconds is not None and elapsed >= max_seconds:
            stopped_by = "time"
            break
        prog = min(1.0, max(frac_steps, frac_time))
        t0 = time.perf_counter()
        for g, b in zip(opt.param_groups, base_lrs):
            # A group may bring its own schedule: "lr_decay" (factor reached at the end), e.g. BARF's pose lr.
            g["lr"] = b * g.get("lr_decay", schedule.lr_decay) ** prog
        occ_active = grid is not None and step >= occupancy.warmup
        if occ_active and (step - occupancy.warmup) % occupancy.every == 0:
            with record_function("train.occupancy_update"):
                grid.update(field.density, fraction=0.25, generator=gen)
            occupied = grid.occupied_fraction  # changes only here

        idx = torch.randint(0, P, (sampling.batch_rays,), generator=gen, device=device)
        if n_kp:
            kpi = torch.randint(0, kp_index.shape[0], (n_kp,), generator=gen, device=device)
            idx = torch.cat([idx, kp_index[kpi]])
        batch = {k: v.index_select(0, idx) for k, v in step_rays.items()}  # ~3x less overhead than v[idx]
        o, d = batch["origins"], batch["dirs"]
        if sampling.pixel_jitter:
            vi = batch["view_idx"]
            jit = torch.rand(d.shape[0], 2, generator=gen, device=device) - 0.5
            d = d / (d * jit_fwd[vi]).sum(-1, keepdim=True) + jit[:, :1] * jit_du[vi] + jit[:, 1:] * jit_dv[vi]
            d = d / torch.linalg.norm(d, dim=-1, keepdim=True)
            batch["dirs"] = d
        if ray_transform is not None:
            o, d = ray_transform(batch["view_idx"], o, d)
            batch["origins"], batch["dirs"] = o, d
        view_dirs = None
        if "near_far" in batch and not dataset.ndc:
            b_near, b_far = batch["near_far"][:, 0], batch["near_far"][:, 1]
        else:
            b_near, b_far = ray_near, ray_far
        if dataset.ndc:
            view_dirs = d / torch.linalg.norm(d, dim=-1, keepdim=True)
            o, d = ndc_rays(dataset.intrinsics[0], o, d, near=1.0)
        ray_bg = background
        if sampling.random_background and has_mask:
            ray_bg = torch.rand(o.shape[0], 3, generator=gen, device=device)
            batch["rgb"] = batch["rgb"] + (1.0 - batch["mask"])[:, None] * (ray_bg - background)
        elif contraction is not None and not has_mask:  # the scene is everything: a see-through field costs
            ray_bg = torch.rand(o.shape[0], 3, generator=gen, device=device)
        settings = replace(step_render, near=b_near, far=b_far, occupancy=grid if occ_active else None, background=ray_bg)
        with record_function("train.render"):
            out = render_rays(o, d, field, settings, view_dirs=view_dirs, perturb=True, generator=gen,
                              return_samples=want_samples)
        if appearance is not None:  # each image's colour transform, on the object's part of the composite
            for key, alpha in (("rgb", "opacity"), ("rgb_coarse", "opacity_coarse")):
                if key in out:
                    out[key] = appearance.composite(batch["view_idx"], out[key], out[alpha], ray_bg)
        if wants_all:  # camera z-depth for the depth prior and the hooks' losses
            cam_z = view_axes[batch["view_idx"]]
            out["zdepth"] = out["depth"] * -(batch["dirs"] / torch.linalg.norm(batch["dirs"], dim=-1, keepdim=True)
                                             * cam_z).sum(-1)
        terms: dict[str, Tensor] = {"rgb": F.mse_loss(out["rgb"], batch["rgb"])}
        if "rgb_coarse" in out:
            terms["rgb_coarse"] = F.mse_loss(out["rgb_coarse"], batch["rgb"])
        if has_mask and losses.mask_loss_weight > 0:
            for key in ("opacity", "opacity_coarse"):
                if key in out:
                    m = F.binary_cross_entropy(out[key].clamp(_BCE_EPS, 1.0 - _BCE_EPS), batch["mask"])
                    terms["mask" if key == "opacity" else "mask_coarse"] = losses.mask_loss_weight * m
        if use_distortion:
            s_ray = sampler_coordinate(out["t"], o, d, near=b_near, far=b_far, box=contraction_box)
            terms["distortion"] = losses.distortion_weight * distortion_loss(s_ray, out["weights"])
        if n_kp:
            terms["sfm_depth"] = losses.sfm_depth_weight * keypoint_depth_loss(
                out["t"][-n_kp:], out["weights"][-n_kp:], kp_depth[kpi])
        if appearance is not None:
            terms["appearance"] = 1e-2 * appearance.penalty()  # LossSettings.appearance_embedding's measurements
        if depth_prior is not None:
            terms["depth_prior"] = depth_prior(batch, out)
        for i, fn in enumerate(hooks.extra_losses):
            terms[f"extra_{i}"] = fn(batch, out)
        loss = sum(terms.values())
        opt.zero_grad(set_to_none=True)
        if loss.requires_grad:
            with record_function("train.backward"):
                loss.backward()
            with record_function("train.optimizer"):
                opt.step()
            if appearance is not None:
                appearance.centre_()
        n_samples_done += int(out["n_evals"])
        n_rays_done += int(idx.shape[0])
        mse = float(terms["rgb"].detach())
        loss_v = float(loss.detach())
        psnr_v = -10.0 * math.log10(max(mse, _MSE_FLOOR))
        elapsed += time.perf_counter() - t0
        step += 1
        extras = {k: float(v.detach()) for k, v in terms.items()}
        extras["samples"] = float(out["n_evals"])  # field evaluations this step (fewer once the grid has carved)
        if grid is not None:
            extras["occupied"] = occupied
        last = StepSnapshot(
            step=step - 1,
            progress=min(1.0, max(step / steps if steps else 0.0, elapsed / max_seconds if max_seconds else 0.0)),
            loss=loss_v, psnr=psnr_v, elapsed=elapsed, lr=opt.param_groups[0]["lr"],
            extras=MappingProxyType(extras),
        )
        if (step - 1) % output.log_every == 0:
            history.append(last.as_dict())
        for cb in hooks.callbacks:
            cb.on_step(last)
        if bar is not None:
            bar.update(1)
            if (step - 1) % output.log_every == 0:
                bar.set_postfix(loss=f"{loss_v:.4f}", psnr=f"{psnr_v:.2f}")
        if (checkpoint_path is not None and step % output.checkpoint_every == 0
                and time.perf_counter() - saved_at >= CHECKPOINT_SPACING * save_cost):
            t_save = time.perf_counter()
            save_checkpoint(checkpoint_path, state(step))
            saved_at = time.perf_counter()
            save_cost = saved_at - t_save
    if bar is not None:
        bar.close()
    if last is not None and (not history or history[-1]["step"] != last.step):
        history.append(last.as_dict())
    call_end(hooks.callbacks, last)
    if checkpoint_path is not None and step > start:
        save_checkpoint(checkpoint_path, state(step))
    field.eval()
    render_kwargs: dict[str, Any] = dict(
        near=(1.0 if dataset.ndc else ray_near), far=(1.0 if dataset.ndc else ray_far), aabb=aabb,
        n_samples=sampling.n_samples, n_importance=sampling.n_importance, occupancy=grid,
        background=background, ndc=dataset.ndc, early_stop_eps=step_render.early_stop_eps,
    )
    if contraction_box is not None:
        render_kwargs["contraction_box"] = contraction_box
    return TrainResult(
        field=field, steps=step, elapsed=elapsed, loss=loss_v, psnr=psnr_v, history=history,
        occupancy=grid, stopped_by=stopped_by, render_kwargs=render_kwargs, samples=n_samples_done,
        samples_per_s=n_samples_done / max(elapsed - elapsed_start, 1e-9),
        rays_per_s=n_rays_done / max(elapsed - elapsed_start, 1e-9), appearance=appearance,
    )
