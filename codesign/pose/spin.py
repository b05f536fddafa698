"""A camera's spin about an object's axis of (near) symmetry: an exhaustive 1-D search against a frozen field.

For an object that looks nearly the same when turned about an axis (a can), the turn of a camera about that
axis is the pose error that local refinement (:func:`~codesign.pose.gauss_newton.levenberg_marquardt_poses`)
cannot remove once it exceeds the width of the print's basin. :func:`search_spin` orbits each camera about the
axis (:func:`turn_about_axis`) over a grid of angles and keeps the best; :meth:`SpinSearchResult.margin` says how
clearly each camera's image picks its spin at all. Scored on the residuals of :mod:`codesign.pose.residuals`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from codesign.data.types import ViewDataset
from codesign.pose.gauss_newton import ResidualRays
from codesign.pose.refine import frozen_parameters
from codesign.pose.residuals import VIEWS_PER_BATCH, RayBatch, render_residuals, view_pixels

__all__ = ["SpinGrid", "SpinSearchResult", "search_spin", "turn_about_axis"]


@dataclass(frozen=True)
class SpinGrid:
    """The turns :func:`search_spin` tries, and how much better one must be to be taken."""

    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """The object's axis of (near) symmetry (world axes, through the search's ``pivot``)."""
    span_deg: float = 25.0
    """Turns over ``[-span_deg, span_deg]`` ..."""
    step_deg: float = 1.0
    """... in steps of this."""
    min_gain: float = 0.03
    """The best turn is taken only if it lowers the camera's loss by more than this fraction."""


@dataclass
class SpinSearchResult:
    """Outcome of :func:`search_spin`.

    Attributes:
        c2w: (N, 4, 4) the cameras turned to their chosen angles.
        turn_deg: (N,) the chosen turn of every camera (0 where no candidate beat the current pose enough).
        offsets_deg: (A,) the candidate turns.
        losses: (N, A) each camera's mean squared residual at every candidate.
    """

    c2w: Tensor
    turn_deg: Tensor
    offsets_deg: Tensor
    losses: Tensor

    def margin(self, window_deg: float = 3.0) -> Tensor:
        """(N,) how clearly each camera's image picks its spin: the lowest loss at least ``window_deg`` away
        from the best candidate, over the best loss, minus 1 (0: another turn explains the image as well).

        A camera that sees mostly a ringed lid has a flat, many-dipped profile, and its spin is then a guess
        however well the optimiser converges. Measured (``benchmarks/bench_pose.py ident``: default can, 100 views
        at 128 px, each camera at its true pose against a field trained on the other half at the true poses):
        median margin 0.60 below 55 deg elevation (lowest tenth 0.30) and the best turn 0.2 deg from the truth
        on average; above 55 deg, median 0.08 (lowest tenth 0.014) and the best turn 2.6 deg away. At refined
        poses the margin ranks the bad cameras (Spearman -0.39 against their errors), where the Cramer-Rao
        bound of :func:`~codesign.pose.gauss_newton.pose_information` does not (+0.15).
        """
        off = self.offsets_deg.to(self.losses.dtype)
        if not window_deg > 0 or float(off.max() - off.min()) <= 2 * float(window_deg):
            raise ValueError(f"margin: window_deg must be > 0 and leave candidates outside +-{window_deg} deg of the "
                             f"best (the search spans {float(off.min()):g}..{float(off.max()):g} deg)")
        best, arg = self.losses.min(-1)
        far = (off[None, :] - off[arg][:, None]).abs() >= float(window_deg)
        rival = torch.where(far, self.losses, torch.full_like(self.losses, float("inf"))).min(-1).values
        return rival / best.clamp_min(torch.finfo(best.dtype).tiny) - 1.0


def turn_about_axis(c2w: Tensor, angle: Tensor, axis: Tensor | Sequence[float], pivot: Tensor) -> Tensor:
    """(..., 4, 4) cameras orbited by ``angle`` (radians, broadcast against ``c2w``'s batch) about the world
    ``axis`` through ``pivot``: orientation and centre turn together, so the object is seen from another side."""
    from codesign.geometry.lie import so3_exp

    axis = torch.nn.functional.normalize(torch.as_tensor(axis, dtype=c2w.dtype), dim=0)
    R = so3_exp(angle.to(c2w.dtype)[..., None] * axis)
    out = c2w.clone()
    out[..., :3, :3] = R @ c2w[..., :3, :3]
    out[..., :3, 3] = (R @ (c2w[..., :3, 3] - pivot)[..., None])[..., 0] + pivot
    return out


def search_spin(
    field_fn,
    views: ViewDataset,
    c2w: Tensor,
    *,
    pivot: Tensor,
    render_kw: dict,
    grid: SpinGrid = SpinGrid(),
    rays: ResidualRays = ResidualRays(per_view=1024),
) -> SpinSearchResult:
    """Orbit each camera about the object's ``grid.axis`` through ``pivot`` to the angle where the frozen field
    best explains its image: an exhaustive 1-D search over ``[-span_deg, span_deg]`` in ``step_deg`` steps
    (:class:`SpinGrid`), every candidate scored on the same rays (:class:`~codesign.pose.gauss_newton.ResidualRays`).

    For an object that is nearly symmetric about an axis (a can), the turn about that axis is the pose error that
    local refinement cannot remove once it exceeds the width of the print's basin: a camera that sees mostly the
    can's ringed lid keeps a spin error of 15-20 deg through joint training and LM. The search scores every
    candidate on the same rays (colour and opacity-vs-mask residuals as in
    :func:`~codesign.pose.gauss_newton.levenberg_marquardt_poses`, forward passes only) and takes the best one only
    if it lowers the camera's loss by more than the fraction ``min_gain``; otherwise the camera stays where it is.
    Follow it with :func:`~codesign.pose.gauss_newton.levenberg_marquardt_poses` for the remaining sub-step error.
    Against a field that has seen the camera the search finds the pose it was trained at
    (:func:`~codesign.pose.recipes.cross_fit_poses` gives it one that has not).
    """
    n = len(views)
    if c2w.shape != (n, 4, 4):
        raise ValueError(f"search_spin: c2w must be ({n}, 4, 4) for {n} views, got {tuple(c2w.shape)}")
    span_deg, step_deg, min_gain = grid.span_deg, grid.step_deg, grid.min_gain
    if not (span_deg > 0 and step_deg > 0 and min_gain >= 0):
        raise ValueError("search_spin: need span_deg > 0, step_deg > 0 and min_gain >= 0")
    kw = {k: v for k, v in render_kw.items() if k not in ("perturb", "early_stop_eps", "background", "ndc")}
    dtype = c2w.dtype
    bg = torch.tensor(views.background, dtype=dtype)
    pivot = torch.as_tensor(pivot, dtype=dtype)
    axis = torch.as_tensor(grid.axis, dtype=dtype)
    k = int(round(span_deg / step_deg))
    offsets = torch.arange(-k, k + 1, dtype=torch.float64) * float(step_deg)
    gen = torch.Generator().manual_seed(int(rays.seed))
    losses = torch.zeros(n, offsets.numel(), dtype=torch.float64)
    with frozen_parameters(field_fn), torch.no_grad():
        for i in range(n):
            pix = view_pixels(views, i, rays.per_view, gen)
            for s0 in range(0, offsets.numel(), VIEWS_PER_BATCH):
                off = offsets[s0:s0 + VIEWS_PER_BATCH]
                P = turn_about_axis(c2w[i].expand(off.numel(), 4, 4), torch.deg2rad(off), axis, pivot)
                b = RayBatch(views, [i] * off.numel(), [pix] * off.numel(),
                           rays.mask_weight if views.masks is not None else 0.0, dtype)
                r, _ = render_residuals(field_fn, b, P, bg, kw, pivot, 1.0, False)
                losses[i, s0:s0 + off.numel()] = b.per_view_loss(r).to(torch.float64)
    here = losses[:, k]
    best, arg = losses.min(-1)
    take = best < (1.0 - float(min_gain)) * here
    turn = torch.where(take, offsets[arg], torch.zeros_like(here))
    out = turn_about_axis(c2w.detach(), torch.deg2rad(turn), axis, pivot)
    return SpinSearchResult(c2w=out, turn_deg=turn, offsets_deg=offsets, losses=losses)
