"""Joint field + camera-pose training in stages: image-space and grid-level coarse-to-fine (BARF for grids).

BARF (seed 000, eqs. 2-3) smooths the photometric loss in the poses by windowing the field's positional
encoding. On a multi-resolution grid the window on its levels alone does not smooth enough: trilinear
interpolation has piecewise-constant spatial gradients even on the coarsest level, and the colour/opacity
targets stay sharp, so early pose gradients come from pixel-sized edges. What widens the basin here is to
blur the *targets* (each view's image and mask by a Gaussian of ``blur_px`` pixels; the field then learns a
blurred object whose renders vary smoothly with the pose) while only the coarse grid levels are open, and
to sharpen both over a few stages (Heo et al. 2023 for hash grids; image pyramids in classic registration).

Each :class:`JointStage` is one :func:`codesign.optim.train.train_field` call on the same field and the
same :class:`~codesign.pose.refine.PoseRefiner` (its ``delta`` carries over): the stage's blurred copy of
the dataset, its own field and pose learning rates (exponential decay within the stage), mask-loss weight,
and grid levels open (:class:`~codesign.pose.schedule.GridCoarseToFine` ramping from ``levels[0]`` to
``levels[1]``, fractions of the level range). A stage may keep the poses frozen for its first
``pose_warmup`` fraction (a freshly initialised field gives pose gradients of arbitrary direction).

Two constraints found by measurement (``benchmarks/bench_pose.py --recipe staged``, default can, 64 px):

* the field's box must hold the blurred targets' halo (~3 ``blur_px`` at the object's distance): a halo
  outside it cannot be rendered, and the cameras then run away along their axes (at 4 px blur, an unpadded
  box drifted the poses 10 deg from zero noise in 300 steps; 2 cm of padding at 0.2 m stopped it);
* the blurred, coarse stages have their own optimum, a few degrees off for small noise (from 1.8 deg it
  went to ~4 deg by the end of the first stage, with 1024 or 4096 rays per step alike, so it is a bias, not
  gradient noise); the sharp stages pull most of it back. Staging pays at moderate noise (sigma 0.05: 4.5
  -> 2.7 deg with the window vs 6.3 without; the single-run BARF window diverged there) and not at small.

Example:
    >>> stages = default_stages(2000)
    >>> [s.steps for s in stages], [s.blur_px for s in stages]
    ([300, 300, 400, 1000], [4.0, 2.0, 1.0, 0.0])
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Sequence

import torch
from torch import nn

from codesign.data.types import ViewDataset
from codesign.fields.grid import GridEncoding
from codesign.optim.train import TrainResult, train_field, train_settings
from codesign.pose.refine import PoseRefiner
from codesign.pose.schedule import GridCoarseToFine, PoseWarmup

__all__ = ["JointStage", "default_stages", "sharp_stages", "blur_views", "train_joint"]


@dataclass(frozen=True)
class JointStage:
    """One stage of :func:`train_joint`.

    Attributes:
        steps: optimiser steps of the stage.
        blur_px: Gaussian std (pixels) applied to the stage's target images and masks (0: sharp).
        levels: (start, end) fraction of the grid's finer levels open at the stage's start and end (linear
            ramp over the stage; ``(1, 1)``: all levels). Ignored when ``c2f`` is off or the field has no grid.
        field_lr, field_lr_end: field learning rate at the stage's start and end (exponential).
        pose_lr, pose_lr_end: pose learning rate at the stage's start and end (exponential).
        mask_weight: weight of the opacity-vs-mask BCE.
        pose_warmup: fraction of the stage during which the poses stay frozen.
        pose_betas: Adam betas of the pose group (``None``: the field's). A slower first moment averages the
            few rays each camera gets per step.
        pose_eps: Adam epsilon of the pose group (``None``: the field's). Comparable to the gradient of a
            well-determined pose component, it damps steps along near-null directions (the can's spin), whose
            noise-only gradients plain Adam would turn into ``lr``-sized random steps.
        pose_dofs: (6,) factors on the gradient of each twist component ``[rho_x, rho_y, rho_z, w_x, w_y, w_z]``
            (camera axes, about the refiner's pivot); 0 keeps a component fixed during the stage. With the
            pivot at the object, ``rho_x, rho_y`` shift its image, ``rho_z`` scales it, ``w_z`` rolls it,
            and ``w_x, w_y`` orbit the camera (change the viewpoint): a blurred, coarse field pins the first
            four but not the orbit, which then only random-walks.
    """

    steps: int
    blur_px: float = 0.0
    levels: tuple[float, float] = (1.0, 1.0)
    field_lr: float = 1e-2
    field_lr_end: float = 1e-3
    pose_lr: float = 1e-3
    pose_lr_end: float = 1e-4
    mask_weight: float = 1.0
    pose_warmup: float = 0.0
    pose_betas: tuple[float, float] | None = None
    pose_eps: float | None = None
    pose_dofs: tuple[float, float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        if int(self.steps) < 1:
            raise ValueError(f"JointStage: steps must be >= 1, got {self.steps}")
        if not self.blur_px >= 0:
            raise ValueError(f"JointStage: blur_px must be >= 0, got {self.blur_px}")
        lo, hi = self.levels
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"JointStage: levels must be 0 <= start <= end <= 1, got {self.levels}")
        for name in ("field_lr", "field_lr_end", "pose_lr", "pose_lr_end"):
            if not getattr(self, name) > 0:
                raise ValueError(f"JointStage: {name} must be > 0, got {getattr(self, name)}")
        if len(self.pose_dofs) != 6 or any(not 0.0 <= float(v) <= 1.0 for v in self.pose_dofs):
            raise ValueError(f"JointStage: pose_dofs must be 6 factors in [0, 1], got {self.pose_dofs}")
        if not 0.0 <= self.pose_warmup < 1.0:
            raise ValueError(f"JointStage: pose_warmup must be in [0, 1), got {self.pose_warmup}")


_NO_ORBIT = (1.0, 1.0, 1.0, 0.0, 0.0, 1.0)


def default_stages(
    steps: int = 3000, *, pose_lr: float = 3e-3, field_lr: float = 1e-2, hold_orbit: int = 0
) -> list[JointStage]:
    """The recipe measured in ``benchmarks/bench_pose.py``: 15 % / 15 % / 20 % / 50 % of ``steps``.

    Blur 4 -> 2 -> 1 -> 0 px with the grid's levels opening from the coarsest to all over the first three
    stages, pose lr ``pose_lr`` decaying to ``pose_lr / 100`` at the end, the mask weight high while blurred.
    ``hold_orbit``: the first this many stages move only image shift, scale and roll (``pose_dofs`` without
    ``w_x, w_y``, which a blurred field does not pin; see :class:`JointStage`). At BARF's 0.15 noise after
    :func:`codesign.pose.init.aim_at_silhouettes` (24 views, 64 px, 1000 steps, ``pose_lr=3e-3``; 6.31 deg after
    the aim) holding it for two stages gave 2.55 deg / 4.7 % against 5.26 deg / 10.9 % with ``hold_orbit=0``.
    """
    if steps < 4:
        raise ValueError(f"default_stages: steps must be >= 4, got {steps}")
    if not 0 <= hold_orbit <= 4:
        raise ValueError(f"default_stages: hold_orbit must be 0..4 stages, got {hold_orbit}")
    n = [round(0.15 * steps), round(0.15 * steps), round(0.2 * steps)]
    n.append(steps - sum(n))
    p = [pose_lr * (0.01 ** f) for f in (0.0, 0.15, 0.3, 0.5, 1.0)]
    stages = [
        JointStage(n[0], blur_px=4.0, levels=(0.0, 0.2), field_lr=field_lr, field_lr_end=field_lr,
                   pose_lr=p[0], pose_lr_end=p[1], mask_weight=1.0, pose_warmup=0.15),
        JointStage(n[1], blur_px=2.0, levels=(0.2, 0.5), field_lr=field_lr, field_lr_end=field_lr,
                   pose_lr=p[1], pose_lr_end=p[2], mask_weight=1.0),
        JointStage(n[2], blur_px=1.0, levels=(0.5, 1.0), field_lr=field_lr, field_lr_end=0.5 * field_lr,
                   pose_lr=p[2], pose_lr_end=p[3], mask_weight=1.0),
        JointStage(n[3], blur_px=0.0, levels=(1.0, 1.0), field_lr=0.5 * field_lr, field_lr_end=0.1 * field_lr,
                   pose_lr=p[3], pose_lr_end=p[4], mask_weight=1.0),
    ]
    return [replace(st, pose_dofs=_NO_ORBIT) if i < hold_orbit else st for i, st in enumerate(stages)]


def sharp_stages(steps: int = 300, *, pose_lr: float = 3e-4, field_lr: float = 1e-2,
                 pose_warmup: float = 0.5) -> list[JointStage]:
    """The recipe for poses within a few pixels (structure from motion): one sharp stage, every grid level open.

    The field first fits the images at the given poses for ``pose_warmup`` of the steps (poses frozen), then the
    poses move at ``pose_lr`` decaying a hundredfold while the field's rate decays tenfold. Without the blurred
    stages of :func:`default_stages` there is no coarse optimum for a good pose to drift to, and a pose starts to
    move only once the field is sharp enough that its gradient is signal. On 40 views of the default can at
    128 px (pose lr 3e-4; ``benchmarks/bench_refine_exact.py``) it moved exact poses 0.03 deg in 300 steps and
    0.07 deg in 1500 (``benchmarks/figures/refine_sharp_exact*.json``), where the staged recipe at 1e-3 moved them
    0.9-1.1 deg in 300.
    """
    if steps < 2:
        raise ValueError(f"sharp_stages: steps must be >= 2, got {steps}")
    return [JointStage(int(steps), blur_px=0.0, levels=(1.0, 1.0), field_lr=field_lr, field_lr_end=0.1 * field_lr,
                       pose_lr=pose_lr, pose_lr_end=0.01 * pose_lr, mask_weight=1.0, pose_warmup=pose_warmup)]


def _gaussian(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """(N, C, H, W) blurred by a Gaussian of std ``sigma`` pixels (radius 3 sigma), edges replicated."""
    from kornia.filters import gaussian_blur2d

    k = 2 * max(1, int(math.ceil(3.0 * sigma))) + 1
    return gaussian_blur2d(x, (k, k), (sigma, sigma), border_type="replicate")


def blur_views(dataset: ViewDataset, sigma_px: float) -> ViewDataset:
    """A copy of ``dataset`` with images and masks blurred by a Gaussian of ``sigma_px`` pixels (0: unchanged).

    Images are blurred as composited (object over the dataset's background colour), so a blurred pixel is
    the blurred mask's mix of object colour and background, as a field rendered over that background gives.
    """
    if not sigma_px >= 0:
        raise ValueError(f"blur_views: sigma_px must be >= 0, got {sigma_px}")
    out = dataset.subset(list(range(len(dataset))))
    if sigma_px == 0:
        return out
    img = dataset.images.permute(0, 3, 1, 2).to(torch.float32)
    out.images = _gaussian(img, float(sigma_px)).permute(0, 2, 3, 1).clamp(0, 1).contiguous().to(dataset.images.dtype)
    if dataset.masks is not None:
        m = dataset.masks[:, None].to(torch.float32)
        out.masks = _gaussian(m, float(sigma_px))[:, 0].clamp(0, 1).to(dataset.masks.dtype)
    out.depths = None  # a blurred depth map is not a depth map
    return out


class _Offset:
    """Callback wrapper: forwards snapshots with ``step`` shifted so per-run logs see one continuous run."""

    def __init__(self, cb, offset: int) -> None:
        self.cb, self.offset = cb, offset

    def on_step(self, s) -> None:
        self.cb.on_step(replace(s, step=s.step + self.offset))


def train_joint(
    field: nn.Module,
    dataset: ViewDataset,
    refiner: PoseRefiner,
    stages: Sequence[JointStage],
    *,
    c2f: bool = True,
    callbacks: Sequence[Any] = (),
    **train_kw,
) -> list[TrainResult]:
    """Train ``field`` and ``refiner`` jointly through ``stages`` (one :func:`train_field` call each).

    Args:
        field: the field (e.g. a ``GridField``) trained from its current state.
        dataset: training views at the (noisy) poses the refiner corrects (``refiner.n_cameras`` views).
        refiner: the camera-mode :class:`PoseRefiner`, given to ``train_field`` as ``ray_transform``.
        stages: the schedule (:func:`default_stages`).
        c2f: apply each stage's grid-level window; ``False`` opens all levels throughout (the ablation; the
            image blur stays).
        callbacks: passed to every stage; their ``on_step`` sees steps numbered across stages.
        train_kw: further :func:`train_settings` keywords (``batch_rays``, ``n_samples``, ``seed``,
            ``occupancy``, ...); not ``steps``, ``lr``, ``lr_decay``, ``mask_loss_weight``, ``callbacks``,
            ``ray_transform`` or ``extra_param_groups``, which the stages set.

    Returns:
        The :class:`TrainResult` of each stage (the last one's ``render_kwargs`` render the result).
    """
    if not stages:
        raise ValueError("train_joint: give at least one JointStage")
    if refiner.mode != "camera" or refiner.n_cameras != len(dataset):
        raise ValueError(
            f"train_joint: need a camera-mode PoseRefiner over the dataset's {len(dataset)} views, got "
            f"mode={refiner.mode!r} with {refiner.n_cameras}"
        )
    taken = {"steps", "lr", "lr_decay", "mask_loss_weight", "callbacks", "ray_transform", "extra_param_groups"}
    bad = sorted(taken & set(train_kw))
    if bad:
        raise ValueError(f"train_joint: {', '.join(bad)} are set per stage (JointStage), not as keywords")
    has_grid = any(isinstance(m, GridEncoding) for m in field.modules())
    results, done = [], 0
    for st in stages:
        ds = blur_views(dataset, st.blur_px)
        cbs: list[Any] = []
        if c2f and has_grid and st.levels != (1.0, 1.0):
            cbs.append(GridCoarseToFine(field, start=0.0, end=1.0, lo=st.levels[0], hi=st.levels[1]))
        cbs.append(PoseWarmup(refiner, until=st.pose_warmup))
        cbs += [_Offset(cb, done) for cb in callbacks]
        extra: dict[str, Any] = {} if st.pose_betas is None else {"betas": tuple(st.pose_betas)}
        if st.pose_eps is not None:
            extra["eps"] = float(st.pose_eps)
        group = refiner.param_group(st.pose_lr, lr_decay=st.pose_lr_end / st.pose_lr, **extra)
        handle = None
        if any(float(v) != 1.0 for v in st.pose_dofs):
            dofs = torch.tensor([float(v) for v in st.pose_dofs], dtype=refiner.delta.dtype, device=refiner.delta.device)
            handle = refiner.delta.register_hook(lambda g, dofs=dofs: g * dofs)
        try:
            res = train_field(field, ds, **train_settings(
                steps=int(st.steps), lr=st.field_lr, lr_decay=st.field_lr_end / st.field_lr,
                mask_loss_weight=st.mask_weight, callbacks=cbs, ray_transform=refiner, extra_param_groups=[group],
                **train_kw,
            ))
        finally:
            if handle is not None:
                handle.remove()
        results.append(res)
        done += int(st.steps)
    return results
