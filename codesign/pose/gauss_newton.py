"""Camera poses against a frozen field by Levenberg-Marquardt on every pixel: the second-order pose step, and
the Cramer-Rao bound of the same least-squares problem.

Adam on the poses during joint training (:func:`codesign.pose.joint.train_joint`) sees a few dozen rays per
camera per step and moves every twist component by about its learning rate. Along a direction the images pin
only weakly, the gradient's signal is smaller than its sampling noise, and the decaying rate stops the pose
wherever it is. A camera's pose given the field is instead a 6-parameter least-squares problem over all its
pixels, cheap to solve exactly:

* residuals ``r = [rgb - image, sqrt(mask_weight) (opacity - mask)]`` per ray, for the rays of every pixel
  of the view's mask box (grown by 4 pixels), or a seeded subset of ``ResidualRays.per_view``
  (:mod:`codesign.pose.residuals`);
* the Jacobian ``J = dr / d xi`` (4 x 6 per ray, ``xi`` the view's twist about ``pivot``, translation in units
  of ``translation_scale`` as in :class:`~codesign.pose.refine.PoseRefiner`) by autograd, one backward pass
  per residual channel through a refiner that gives every ray its own copy of the twist (a ray depends only
  on its own copy, so the summed gradient is the per-ray Jacobian);
* per camera the damped normal equations ``(J^T J + lambda diag(J^T J)) s = -J^T r``, the step taken only if
  the camera's loss on the same rays falls, ``lambda`` divided by 3 on success and multiplied by 4 on failure.

Cameras are independent given the field, so each keeps its own ``lambda`` and stops on its own.
:func:`pose_information` turns the same residuals and Jacobians into each camera's Cramer-Rao covariance: which
cameras the images pin at all, and along which axis they do not. The recipes that alternate these steps with
field training (:func:`~codesign.pose.recipes.polish_poses`, :func:`~codesign.pose.recipes.cross_fit_poses`)
are in :mod:`codesign.pose.recipes`; the global search over a camera's spin about an object's axis is in
:mod:`codesign.pose.spin`.

Example:
    >>> from codesign.pose.gauss_newton import levenberg_marquardt_poses
    >>> # res = levenberg_marquardt_poses(field, views, views.c2w, pivot=centre, translation_scale=0.2,
    >>> #                                 render_kw=dict(near=0.0, far=1.0, aabb=views.aabb, n_samples=32))
"""

from __future__ import annotations

from dataclasses import dataclass, field as dc_field

import torch
from torch import Tensor

from codesign.data.types import ViewDataset
from codesign.pose.refine import PoseRefiner, frozen_parameters
from codesign.pose.residuals import VIEWS_PER_BATCH, RayBatch, render_residuals, view_pixels

__all__ = ["LMResult", "LMSchedule", "PoseInformation", "ResidualRays", "levenberg_marquardt_poses", "pose_information"]

_MAX_STEP = 0.05
"""LM steps whose largest twist component exceeds this are scaled down to it (radians; units of
``translation_scale``)."""


@dataclass(frozen=True)
class ResidualRays:
    """The rays a camera's residuals are taken on, fixed for a run (:mod:`codesign.pose.residuals`)."""

    per_view: int | None = 2048
    """Rays of each view (:func:`~codesign.pose.residuals.view_pixels`: its mask box grown by 4 pixels; ``None``:
    every pixel of it). Views are rendered 8 at a time (memory in LM: ``8 * per_view`` rays with graph)."""
    mask_weight: float = 1.0
    """Weight of the opacity residual (0: colour only; ignored without masks)."""
    seed: int = 0
    """Seeds the ray subsets."""


@dataclass(frozen=True)
class LMSchedule:
    """How long :func:`levenberg_marquardt_poses` runs and how damped it starts."""

    iterations: int = 5
    """LM iterations (each: one Jacobian pass, one trial render)."""
    damping: float = 1e-3
    """Initial ``lambda``."""


@dataclass
class LMResult:
    """Outcome of :func:`levenberg_marquardt_poses`.

    Attributes:
        c2w: (N, 4, 4) refined poses.
        losses: mean squared residual over all cameras' rays before the first iteration and after each.
        accepted: number of cameras whose step was taken, per iteration.
        damping: (N,) each camera's final ``lambda``.
    """

    c2w: Tensor
    losses: list[float] = dc_field(default_factory=list)
    accepted: list[int] = dc_field(default_factory=list)
    damping: Tensor | None = None


def _lm_render_kw(render_kw: dict) -> dict:
    """``render_kw`` for the deterministic, differentiable renders of the pose steps (no jitter, no early stop,
    no occupancy skipping: a skipped sample has no gradient)."""
    return {k: v for k, v in render_kw.items() if k not in ("perturb", "early_stop_eps", "background", "occupancy", "ndc")}


def _fixed_batches(views: ViewDataset, dtype, rays: ResidualRays) -> list[RayBatch]:
    """Every view's rays (:func:`view_pixels`, seeded once) in groups of :data:`VIEWS_PER_BATCH` views."""
    n = len(views)
    gen = torch.Generator().manual_seed(int(rays.seed))
    pix = [view_pixels(views, i, rays.per_view, gen) for i in range(n)]
    w = rays.mask_weight if views.masks is not None else 0.0
    return [RayBatch(views, g, [pix[i] for i in g], w, dtype)
            for g in (list(range(s, min(s + VIEWS_PER_BATCH, n))) for s in range(0, n, VIEWS_PER_BATCH))]


def _normal_equations(b: RayBatch, r: Tensor, per_ray: PoseRefiner) -> tuple[Tensor, Tensor, Tensor]:
    """Per view of ``b``: ``J^T J`` (m, 6, 6), ``J^T r`` (m, 6) and the sum of squared residuals (m,), float64;
    one backward pass per residual channel."""
    J = torch.empty(r.shape[0], r.shape[1], 6, dtype=torch.float64)
    for k in range(r.shape[1]):
        (g,) = torch.autograd.grad(r[:, k].sum(), per_ray.delta, retain_graph=k + 1 < r.shape[1])
        J[:, k] = g.to(torch.float64)
    rr = r.detach().to(torch.float64)
    m = len(b.idx)
    H = torch.zeros(m, 6, 6, dtype=torch.float64).index_add_(0, b.view, J.transpose(1, 2) @ J)
    gvec = torch.zeros(m, 6, dtype=torch.float64).index_add_(0, b.view, (J.transpose(1, 2) @ rr[..., None])[..., 0])
    sq = torch.zeros(m, dtype=torch.float64).index_add_(0, b.view, (rr**2).sum(-1))
    return H, gvec, sq


def levenberg_marquardt_poses(
    field_fn,
    views: ViewDataset,
    c2w: Tensor,
    *,
    pivot: Tensor,
    translation_scale: float,
    render_kw: dict,
    schedule: LMSchedule = LMSchedule(),
    rays: ResidualRays = ResidualRays(),
) -> LMResult:
    """Refine every camera's pose against the frozen ``field_fn`` (module docs).

    Args:
        field_fn: the field; its parameters get no gradient here.
        views: images (and masks, for the opacity residual) of the cameras; ``views.background`` is rendered
            behind the field.
        c2w: (N, 4, 4) the current poses of ``views`` (e.g. a refiner's ``corrected_poses()``).
        pivot, translation_scale: the twist's parametrisation (:class:`PoseRefiner`); the object centre and the
            camera distance make its six components comparable.
        render_kw: :func:`render_rays` keywords (``near``, ``far``, ``aabb``, ``n_samples``); rendering is
            deterministic (no jitter, no early stop) so that a step is judged on the loss it was computed for.
        schedule: iterations and initial ``lambda`` (:class:`LMSchedule`).
        rays: the rays per view, the mask residual's weight and their seed (:class:`ResidualRays`).

    Steps whose largest twist component exceeds 0.05 (radians; units of ``translation_scale``) are scaled down
    to it.
    """
    n = len(views)
    if c2w.shape != (n, 4, 4):
        raise ValueError(f"levenberg_marquardt_poses: c2w must be ({n}, 4, 4) for {n} views, got {tuple(c2w.shape)}")
    iterations, damping = schedule.iterations, schedule.damping
    if iterations < 0 or not damping > 0:
        raise ValueError("levenberg_marquardt_poses: need iterations >= 0 and damping > 0")
    kw = _lm_render_kw(render_kw)
    dtype = c2w.dtype
    bg = torch.tensor(views.background, dtype=dtype)
    batches = _fixed_batches(views, dtype, rays)
    pivot = torch.as_tensor(pivot, dtype=dtype)
    poses = c2w.detach().clone()
    lam = torch.full((n,), float(damping), dtype=torch.float64)
    res = LMResult(c2w=poses)

    def render(b: RayBatch, P: Tensor, grad: bool):
        return render_residuals(field_fn, b, P, bg, kw, pivot, translation_scale, grad)

    with frozen_parameters(field_fn):
        loss_now = torch.zeros(n, dtype=torch.float64)
        for b in batches:
            r, _ = render(b, poses[b.idx], False)
            loss_now[b.idx] = b.per_view_loss(r).to(torch.float64)
        res.losses.append(float(loss_now.mean()))
        for _ in range(int(iterations)):
            accepted = 0
            for b in batches:
                P = poses[b.idx]
                r, per_ray = render(b, P, True)
                H, gvec, _ = _normal_equations(b, r, per_ray)
                m = len(b.idx)
                # Levenberg-Marquardt: damp each component by its own curvature (Marquardt's scaling).
                diag = torch.diagonal(H, dim1=1, dim2=2).clamp_min(1e-12)
                A = H + (lam[b.idx][:, None] * diag)[..., None] * torch.eye(6, dtype=torch.float64)
                step = torch.linalg.solve(A, -gvec[..., None])[..., 0]
                big = step.abs().amax(-1, keepdim=True)
                step = step * (_MAX_STEP / big.clamp_min(_MAX_STEP))
                trial = PoseRefiner(m, mode="camera", poses=P, pivot=pivot, translation_scale=translation_scale).to(dtype)
                with torch.no_grad():
                    trial.delta.copy_(step.to(dtype))
                    Pn = trial.corrected_poses()
                rn, _ = render(b, Pn, False)
                new = b.per_view_loss(rn).to(torch.float64)
                ok = new < loss_now[b.idx]
                idx = torch.tensor(b.idx)
                poses[idx[ok]] = Pn[ok].detach()
                loss_now[idx[ok]] = new[ok]
                lam[idx] = torch.where(ok, lam[idx] / 3.0, lam[idx] * 4.0).clamp(1e-7, 1e7)
                accepted += int(ok.sum())
            res.losses.append(float(loss_now.mean()))
            res.accepted.append(accepted)
    res.c2w, res.damping = poses, lam
    return res


@dataclass
class PoseInformation:
    """Outcome of :func:`pose_information`: how well each camera's image pins its pose, given the field.

    Attributes:
        information: (N, 6, 6) Fisher information of the twist ``[rho, w]`` (:class:`PoseRefiner`'s, about the
            pivot; rotation in radians, translation in units of ``translation_scale``): ``J^T J / noise``.
        noise: (N,) the residual variance per channel at the given pose (squared residuals over rays x
            channels - 6), the noise level the bound assumes.
        covariance: (N, 6, 6) its inverse (eigenvalues below ``1e-12`` of the largest count as that floor, so a
            direction the image does not pin gets a huge but finite variance).
        rays: (N,) rays that entered each camera's sums.
    """

    information: Tensor
    noise: Tensor
    covariance: Tensor
    rays: Tensor

    @property
    def std(self) -> Tensor:
        """(N, 6) standard deviation of each twist component (radians; units of ``translation_scale``)."""
        return torch.diagonal(self.covariance, dim1=1, dim2=2).clamp_min(0).sqrt()

    def rotation_std_deg(self) -> Tensor:
        """(N,) the standard deviation (deg) of the camera's rotation along its least-pinned axis (the largest
        eigenvalue of the rotation block of the covariance: translation marginalised out)."""
        return torch.rad2deg(torch.linalg.eigvalsh(self.covariance[:, 3:, 3:])[:, -1].clamp_min(0).sqrt())

    def weakest_rotation_axis(self, c2w: Tensor) -> Tensor:
        """(N, 3) the least-pinned rotation axis of each camera in world axes (the twist's rotation is in camera
        axes): for a camera that sees only a can's lid, the can's axis."""
        _, vec = torch.linalg.eigh(self.covariance[:, 3:, 3:])
        return (c2w[:, :3, :3].to(vec.dtype) @ vec[:, :, -1:])[..., 0]


def pose_information(
    field_fn,
    views: ViewDataset,
    c2w: Tensor,
    *,
    pivot: Tensor,
    translation_scale: float,
    render_kw: dict,
    rays: ResidualRays = ResidualRays(per_view=4096),
) -> PoseInformation:
    """Each camera's pose uncertainty given the frozen field: the Gauss-Newton (Cramer-Rao) covariance
    ``noise * (J^T J)^-1`` of its twist, from the residuals and Jacobians of :func:`levenberg_marquardt_poses`.

    A camera whose image does not change along some direction gets a standard deviation orders of magnitude above
    the others along it (tested: an ellipsoid coloured by height only, spin about its axis ~7000 deg against
    0.14-0.21 deg for a textured blob; :meth:`PoseInformation.weakest_rotation_axis` is that axis). The bound takes
    the field as exact and the residuals as independent noise, so it is a floor: the joint problem, where the field
    can also move, pins poses less. Score cameras against a field that has not seen them (a
    :func:`~codesign.pose.recipes.cross_fit_poses` fold's field): against the field a camera was trained with, the
    bound measures how sharply that field memorised its pose (on the default can's 100 views, a median 0.017 deg for
    every camera, lid views included). Even against fields trained on the other half of the cameras, the default
    can's bound is 0.024 deg (median) for cameras below 55 deg elevation and 0.027 deg above, about the can's axis
    (``|z|`` 0.999), while LM against such a true-pose field gets the former to 0.38 deg only and leaves the lid
    views at 5.6 deg: there the error is set by the field's model error and the loss's local minima, not by pixel
    noise. Read the values as a ranking and the axis as the weak direction, not as error bars; the residual variance
    (``noise``) against a field that did not see the camera compares two sets of poses (``benchmarks/bench_pose.py
    ident``). Arguments as :func:`levenberg_marquardt_poses`.
    """
    n = len(views)
    if c2w.shape != (n, 4, 4):
        raise ValueError(f"pose_information: c2w must be ({n}, 4, 4) for {n} views, got {tuple(c2w.shape)}")
    dtype = c2w.dtype
    bg = torch.tensor(views.background, dtype=dtype)
    pivot = torch.as_tensor(pivot, dtype=dtype)
    H = torch.zeros(n, 6, 6, dtype=torch.float64)
    sq = torch.zeros(n, dtype=torch.float64)
    counts = torch.zeros(n, dtype=torch.long)
    channels = 3
    with frozen_parameters(field_fn):
        for b in _fixed_batches(views, dtype, rays):
            r, per_ray = render_residuals(field_fn, b, c2w.detach()[b.idx], bg, _lm_render_kw(render_kw), pivot,
                                          translation_scale, True)
            H[b.idx], _, sq[b.idx] = _normal_equations(b, r, per_ray)
            counts[b.idx] = torch.tensor([p.shape[0] for p in b.pixels])
            channels = r.shape[1]
    noise = sq / (counts.to(torch.float64) * channels - 6.0).clamp_min(1.0)
    info = H / noise.clamp_min(1e-30)[:, None, None]
    val, vec = torch.linalg.eigh(info)
    val = val.clamp_min(1e-12 * val[:, -1:].clamp_min(1e-30))
    cov = vec @ torch.diag_embed(1.0 / val) @ vec.transpose(1, 2)
    return PoseInformation(information=info, noise=noise, covariance=cov, rays=counts)
