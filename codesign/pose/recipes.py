"""Recipes that alternate the second-order pose step with field training: polishing and cross-fitting.

Alternating :func:`~codesign.pose.gauss_newton.levenberg_marquardt_poses` with field training is
block-coordinate descent of the joint problem (:func:`polish_poses`, ``benchmarks/bench_pose.py joint
--polish``): the field re-fits the poses, the poses re-fit the field.

That alternation stalls because a field memorises every camera it is trained on at the pose it was given.
Measured on the default can (128 px, 100 views, each camera orbited about the can's axis by N(0, 3 deg), a
field trained 2000 steps at those poses): the loss of a camera over turns of +-10 deg has its minimum at the
pose it was trained at (5 of 10 cameras exactly there), while a field trained on the other half of the
cameras puts the minimum near the true pose. :func:`cross_fit_poses` therefore refines each fold of cameras
against fresh fields trained without it, and gives cameras whose spin about an object's symmetry axis is
beyond the print's basin (those that see mostly a can's ringed lid) a global 1-D search first
(:func:`~codesign.pose.spin.search_spin`).
"""

from __future__ import annotations

from dataclasses import dataclass, field as dc_field
from typing import Callable

from torch import Tensor

from codesign.data.types import ViewDataset
from codesign.pose.gauss_newton import LMResult, LMSchedule, ResidualRays, levenberg_marquardt_poses
from codesign.pose.spin import SpinGrid, SpinSearchResult, search_spin

__all__ = ["CrossFitResult", "CrossFitSchedule", "FoldRefine", "PolishResult", "PolishSchedule", "cross_fit_poses",
           "polish_poses"]


@dataclass
class PolishResult:
    """Outcome of :func:`polish_poses`: the final poses, each round's LM result, each refit's training result."""

    c2w: Tensor
    rounds: list[LMResult]
    refits: list


@dataclass(frozen=True)
class PolishSchedule:
    """:func:`polish_poses`'s rounds: LM on the poses, then a field refit at the poses it found."""

    rounds: int = 2
    """LM rounds (a field refit between each two)."""
    lm_iterations: int = 6
    """Iterations of :func:`levenberg_marquardt_poses` per round."""
    field_steps: int = 400
    """Steps of :func:`codesign.optim.train.train_field` (lr 2e-3) before each round but the first."""
    rays_per_view: int | None = 1024
    """LM's rays per camera (``None``: every pixel)."""
    seed: int = 0
    """Seeds round ``k``'s field refit and LM rays (``seed + k``)."""


def polish_poses(
    field,
    views: ViewDataset,
    c2w: Tensor,
    *,
    pivot: Tensor,
    translation_scale: float,
    render_kw: dict,
    schedule: PolishSchedule = PolishSchedule(),
    **train_kw,
) -> PolishResult:
    """Alternate :func:`levenberg_marquardt_poses` with field training at the poses it found (``schedule.rounds``
    LM rounds, ``schedule.field_steps`` of :func:`codesign.optim.train.train_field` at lr 2e-3 between them), after
    :func:`codesign.pose.joint.train_joint`. ``train_kw`` go to ``train_settings`` (``batch_rays``, ``n_samples``,
    ``occupancy``, ``random_background``, ...); ``field`` is trained in place.

    Measured (``benchmarks/bench_pose.py joint``, 100 views at 128 px, BARF noise 0.15, after :func:`train_joint`):
    mean rotation error 2.75 -> 2.39 -> 2.33 deg over two rounds of 6 iterations (~160 s each on 2 cores). What it
    does not fix is a can's spin: a field fitted to cameras spun by a few degrees each learns the label's print
    blurred, and then pins no camera's spin (64 px, 24 views, cameras spun by N(0, 3 deg) about the can's axis, a
    field trained at those poses: LM takes their spread of 3.49 deg only to 3.33 deg). :func:`cross_fit_poses` does
    better (module docs).
    """
    from codesign.optim.train import train_field, train_settings

    rounds, field_steps = schedule.rounds, schedule.field_steps
    if rounds < 1 or field_steps < 0:
        raise ValueError(f"polish_poses: need rounds >= 1 and field_steps >= 0, got {rounds}, {field_steps}")
    taken = {"steps", "lr", "lr_decay", "mask_loss_weight", "seed", "ray_transform", "extra_param_groups"}
    bad = sorted(taken & set(train_kw))
    if bad:
        raise ValueError(f"polish_poses: {', '.join(bad)} are set by polish_poses, not as keywords")
    poses = c2w.detach().clone()
    lms, refits = [], []
    for k in range(int(rounds)):
        if k > 0 and field_steps > 0:
            ds = views.subset(list(range(len(views))))
            ds.c2w = poses.to(views.c2w.dtype)
            refits.append(train_field(field, ds, **train_settings(steps=int(field_steps), lr=2e-3, lr_decay=0.5,
                                      mask_loss_weight=1.0, seed=schedule.seed + k, **train_kw)))
        out = levenberg_marquardt_poses(field, views, poses, pivot=pivot, translation_scale=translation_scale,
                                        render_kw=render_kw, schedule=LMSchedule(iterations=schedule.lm_iterations),
                                        rays=ResidualRays(per_view=schedule.rays_per_view, seed=schedule.seed + k))
        poses = out.c2w
        lms.append(out)
    return PolishResult(c2w=poses, rounds=lms, refits=refits)


@dataclass
class CrossFitResult:
    """Outcome of :func:`cross_fit_poses`: the final poses, the folds, per round each fold's LM result
    (``rounds[r][k]`` refined the cameras ``folds[k]``) and its field's training PSNR, and the spin searches
    (fold by fold, for the rounds that ran one)."""

    c2w: Tensor
    folds: list[list[int]]
    rounds: list[list[LMResult]]
    fold_psnr: list[list[float]]
    searches: list[SpinSearchResult] = dc_field(default_factory=list)


@dataclass(frozen=True)
class CrossFitSchedule:
    """:func:`cross_fit_poses`'s folds and rounds, and the field each fold is refined against."""

    folds: int = 2
    """Interleaved groups of cameras (>= 2); each fold's field is trained on the other ``folds - 1``."""
    rounds: int = 2
    """Cross-fitting rounds."""
    field_steps: int = 2000
    """Steps of :func:`codesign.optim.train.train_field` per fold field."""
    field_lr: float = 1e-2
    """Their learning rate."""
    seed: int = 0
    """Seeds round ``r``'s field for fold ``k`` (``seed + 1000 r + k``), its spin search and LM (``seed + r``)."""
    callback: Callable[[int, Tensor], None] | None = None
    """Called as ``callback(round, poses)`` after every round."""


@dataclass(frozen=True)
class FoldRefine:
    """How :func:`cross_fit_poses` moves a fold's cameras against its field (mask weight 1)."""

    lm_iterations: int = 6
    """Iterations of :func:`levenberg_marquardt_poses`."""
    rays_per_view: int | None = 2048
    """LM's rays per camera (``None``: every pixel)."""
    spin_axis: tuple[float, float, float] | None = None
    """A symmetry axis (e.g. ``(0, 0, 1)``): the first ``spin_rounds`` rounds start with :func:`search_spin` about it."""
    spin_rounds: int = 1
    """Rounds that search the spin first (with ``spin_axis``)."""


def cross_fit_poses(
    make_field,
    views: ViewDataset,
    c2w: Tensor,
    *,
    pivot: Tensor,
    translation_scale: float,
    schedule: CrossFitSchedule = CrossFitSchedule(),
    refine: FoldRefine = FoldRefine(),
    **train_kw,
) -> CrossFitResult:
    """Refine every camera against a field that never saw it: K-fold cross-fitting of the poses.

    A field pins no camera it was trained on (module doc). Each round trains, for every fold of cameras, a fresh
    field (``make_field()``) on the other folds' cameras at the current poses, then moves the fold's cameras by LM
    against it, so each camera is pulled toward the consensus of the rest. ``train_kw`` go to ``train_settings``
    (``batch_rays``, ``n_samples``, ``occupancy``, ``random_background``, ...). After the last round train the
    final field on all views at ``result.c2w``.

    Measured (default can, 100 views at 128 px, BARF noise 0.15, from the poses after joint training and two
    :func:`polish_poses` rounds; 2 folds, fields of 2000 steps, LM on 2048 rays per view): mean rotation error
    2.33 -> 2.17 -> 2.02 -> 1.92 deg over three rounds (~9.5 min each on 2 cores), up to each camera's spin
    about the can's axis 0.67 -> 0.34 deg and 2.28 -> 1.20 % of the object size. A fourth round with
    :func:`search_spin` first: 1.92 -> 1.46 deg (cameras above 55 deg elevation 5.58 -> 3.22 deg). The whole
    benchmark (``joint --polish 2 --cross-fit 3 --spin-rounds 2``): 2.28 -> 1.82 -> 1.69 -> 1.63 deg, camera centres
    5.46 -> 3.77 %, modulo spin 0.33 deg / 1.09 %, held-out PSNR 33.61 dB (33.88 with the true poses).

    Args:
        make_field: a callable returning a fresh, untrained field (called ``folds * rounds`` times).
        views: every camera's image and mask.
        c2w: (N, 4, 4) the current poses (e.g. after :func:`codesign.pose.joint.train_joint`).
        pivot, translation_scale: the twist's parametrisation (:func:`levenberg_marquardt_poses`).
        schedule, refine: see :class:`CrossFitSchedule`, :class:`FoldRefine`.
    """
    from codesign.optim.train import train_field, train_settings

    n, folds, rounds, seed = len(views), int(schedule.folds), int(schedule.rounds), schedule.seed
    if c2w.shape != (n, 4, 4):
        raise ValueError(f"cross_fit_poses: c2w must be ({n}, 4, 4) for {n} views, got {tuple(c2w.shape)}")
    if not 2 <= folds <= n:
        raise ValueError(f"cross_fit_poses: folds must be between 2 and the number of views ({n}), got {folds}")
    if rounds < 1 or schedule.field_steps < 1:
        raise ValueError(f"cross_fit_poses: need rounds >= 1 and field_steps >= 1, got {rounds}, {schedule.field_steps}")
    taken = {"steps", "lr", "mask_loss_weight", "seed", "ray_transform", "extra_param_groups"}
    bad = sorted(taken & set(train_kw))
    if bad:
        raise ValueError(f"cross_fit_poses: {', '.join(bad)} are set by cross_fit_poses, not as keywords")
    train_kw.setdefault("progress", False)
    groups = [list(range(k, n, folds)) for k in range(folds)]
    poses = c2w.detach().clone()
    out = CrossFitResult(c2w=poses, folds=groups, rounds=[], fold_psnr=[])
    for r in range(rounds):
        lms, psnrs = [], []
        new = poses.clone()
        for k, held in enumerate(groups):
            seen = [i for i in range(n) if i % folds != k]
            ds = views.subset(seen)
            ds.c2w = poses[seen].to(views.c2w.dtype)
            field = make_field()
            res = train_field(field, ds, **train_settings(steps=int(schedule.field_steps), lr=schedule.field_lr,
                              mask_loss_weight=1.0, seed=seed + 1000 * r + k, **train_kw))
            rkw = {key: res.render_kwargs[key] for key in ("near", "far", "aabb", "n_samples") if key in res.render_kwargs}
            start, held_views = poses[held], views.subset(held)
            if refine.spin_axis is not None and r < int(refine.spin_rounds):
                found = search_spin(field, held_views, start, pivot=pivot,
                                    render_kw={**rkw, "occupancy": res.render_kwargs.get("occupancy")},
                                    grid=SpinGrid(axis=refine.spin_axis),
                                    rays=ResidualRays(per_view=1024, seed=seed + r))
                start = found.c2w
                out.searches.append(found)
            lm = levenberg_marquardt_poses(field, held_views, start, pivot=pivot, translation_scale=translation_scale,
                                           render_kw=rkw, schedule=LMSchedule(iterations=refine.lm_iterations),
                                           rays=ResidualRays(per_view=refine.rays_per_view, seed=seed + r))
            new[held] = lm.c2w
            lms.append(lm)
            psnrs.append(float(res.psnr))
        poses = new
        out.rounds.append(lms)
        out.fold_psnr.append(psnrs)
        if schedule.callback is not None:
            schedule.callback(r, poses)
    out.c2w = poses
    return out
