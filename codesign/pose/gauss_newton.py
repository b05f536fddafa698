"""Camera poses against a frozen field by Levenberg-Marquardt on every pixel: the second-order pose step.

Adam on the poses during joint training (:func:`codesign.pose.joint.train_joint`) sees a few dozen rays per
camera per step and moves every twist component by about its learning rate. Along a direction the images pin
only weakly, the gradient's signal is smaller than its sampling noise, and the decaying rate stops the pose
wherever it is. A camera's pose given the field is instead a 6-parameter least-squares problem over all its
pixels, cheap to solve exactly:

* residuals ``r = [rgb - image, sqrt(mask_weight) (opacity - mask)]`` per ray, for the rays of every pixel
  of the view's mask box (grown by ``dilate``), or a seeded subset of ``rays_per_view``;
* the Jacobian ``J = dr / d xi`` (4 x 6 per ray, ``xi`` the view's twist about ``pivot``, translation in units
  of ``translation_scale`` as in :class:`~codesign.pose.refine.PoseRefiner`) by autograd, one backward pass
  per residual channel through a refiner that gives every ray its own copy of the twist (a ray depends only
  on its own copy, so the summed gradient is the per-ray Jacobian);
* per camera the damped normal equations ``(J^T J + lambda diag(J^T J)) s = -J^T r``, the step taken only if
  the camera's loss on the same rays falls, ``lambda`` divided by 3 on success and multiplied by 4 on failure.

Cameras are independent given the field, so each keeps its own ``lambda`` and stops on its own. Alternating
this with field training is block-coordinate descent of the joint problem (``benchmarks/bench_pose.py
--polish``): the field re-fits the poses, the poses re-fit the field.

That alternation stalls because a field memorises every camera it is trained on at the pose it was given.
Measured on the default can (128 px, 100 views, each camera orbited about the can's axis by N(0, 3 deg), a
field trained 2000 steps at those poses): the loss of a camera over turns of +-10 deg has its minimum at the
pose it was trained at (5 of 10 cameras exactly there), while a field trained on the other half of the
cameras puts the minimum near the true pose. :func:`cross_fit_poses` therefore refines each fold of cameras
against fresh fields trained without it, and :func:`search_spin` gives cameras whose spin about an object's
symmetry axis is beyond the print's basin (those that see mostly a can's ringed lid) a global 1-D search.
:func:`pose_information` turns the same residuals and Jacobians into each camera's Cramer-Rao covariance: which
cameras the images pin at all, and along which axis they do not.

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
from codesign.geometry.camera import pixel_rays
from codesign.pose.refine import PoseRefiner, _frozen, mask_box
from codesign.render.renderer import render_rays

__all__ = [
    "CrossFitResult", "LMResult", "PolishResult", "PoseInformation", "SpinSearchResult", "cross_fit_poses",
    "levenberg_marquardt_poses", "polish_poses", "pose_information", "search_spin",
]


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


def _view_pixels(views: ViewDataset, i: int, dilate: int | None, rays_per_view: int | None, gen) -> Tensor:
    """(P, 2) integer (u, v) pixels of view ``i``: its mask box grown by ``dilate`` (or the whole image)."""
    h, w = views.images.shape[1:3]
    u0, v0, u1, v1 = (0, 0, w, h) if views.masks is None or dilate is None else mask_box(views.masks[i], dilate)
    vv, uu = torch.meshgrid(torch.arange(v0, v1), torch.arange(u0, u1), indexing="ij")
    pix = torch.stack([uu.reshape(-1), vv.reshape(-1)], -1)
    if rays_per_view is not None and pix.shape[0] > rays_per_view:
        pix = pix[torch.randperm(pix.shape[0], generator=gen)[:rays_per_view]]
    return pix


class _Batch:
    """The fixed rays of a group of views: pixels, targets, and their camera index."""

    def __init__(self, views: ViewDataset, idx: list[int], pixels: list[Tensor], mask_weight: float, dtype) -> None:
        self.idx, self.pixels = idx, pixels
        self.view = torch.cat([torch.full((p.shape[0],), j, dtype=torch.long) for j, p in enumerate(pixels)])
        tgt = []
        for i, p in zip(idx, pixels):
            rgb = views.images[i].to(dtype)[p[:, 1], p[:, 0]]
            if views.masks is not None and mask_weight > 0:
                m = views.masks[i].to(dtype)[p[:, 1], p[:, 0]]
                rgb = torch.cat([rgb, mask_weight**0.5 * m[:, None]], -1)
            tgt.append(rgb)
        self.target = torch.cat(tgt)
        self.with_mask = self.target.shape[1] == 4
        self.sqrt_w = mask_weight**0.5

    def rays(self, views: ViewDataset, c2w: Tensor) -> tuple[Tensor, Tensor]:
        os_, ds_ = [], []
        for j, (i, p) in enumerate(zip(self.idx, self.pixels)):
            o, d = pixel_rays(views.intrinsics[i], c2w[j], pixels=p.to(c2w.dtype) + 0.5)
            os_.append(o)
            ds_.append(d)
        return torch.cat(os_), torch.cat(ds_)

    def residual(self, out: dict) -> Tensor:
        pred = out["rgb"]
        if self.with_mask:
            pred = torch.cat([pred, self.sqrt_w * out["opacity"][:, None]], -1)
        return pred - self.target

    def per_view_loss(self, r: Tensor) -> Tensor:
        sq = (r.detach() ** 2).sum(-1)
        n = len(self.idx)
        return torch.zeros(n, dtype=sq.dtype).index_add_(0, self.view, sq) / torch.bincount(self.view, minlength=n).to(sq.dtype)


def _lm_render_kw(render_kw: dict) -> dict:
    """``render_kw`` for the deterministic, differentiable renders of the pose steps (no jitter, no early stop,
    no occupancy skipping: a skipped sample has no gradient)."""
    return {k: v for k, v in render_kw.items() if k not in ("perturb", "early_stop_eps", "background", "occupancy", "ndc")}


def _fixed_batches(views: ViewDataset, dtype, *, dilate, rays_per_view, views_per_batch: int, mask_weight: float,
                   seed: int) -> list[_Batch]:
    """Every view's rays (:func:`_view_pixels`, seeded once) in groups of ``views_per_batch`` views."""
    n = len(views)
    gen = torch.Generator().manual_seed(int(seed))
    pix = [_view_pixels(views, i, dilate, rays_per_view, gen) for i in range(n)]
    w = mask_weight if views.masks is not None else 0.0
    return [_Batch(views, g, [pix[i] for i in g], w, dtype)
            for g in (list(range(s, min(s + int(views_per_batch), n))) for s in range(0, n, int(views_per_batch)))]


def _render_residual(field_fn, views: ViewDataset, b: _Batch, P: Tensor, bg: Tensor, kw: dict, pivot: Tensor,
                     translation_scale: float, grad: bool):
    """Residuals of batch ``b`` at poses ``P``; with ``grad`` also the per-ray refiner whose ``delta`` they depend
    on (every ray has its own copy of its view's twist, so a summed gradient is the per-ray Jacobian)."""
    o, d = b.rays(views, P)
    if not grad:
        with torch.no_grad():
            return b.residual(render_rays(o, d, field_fn, background=bg, early_stop_eps=0.0, **kw)), None
    per_ray = PoseRefiner(o.shape[0], mode="camera", poses=P[b.view], pivot=pivot,
                          translation_scale=translation_scale).to(P.dtype)
    o2, d2 = per_ray(torch.arange(o.shape[0]), o, d)
    return b.residual(render_rays(o2, d2, field_fn, background=bg, early_stop_eps=0.0, **kw)), per_ray


def _normal_equations(b: _Batch, r: Tensor, per_ray: PoseRefiner) -> tuple[Tensor, Tensor, Tensor]:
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
    iterations: int = 5,
    mask_weight: float = 1.0,
    dilate: int | None = 4,
    rays_per_view: int | None = 2048,
    views_per_batch: int = 8,
    damping: float = 1e-3,
    max_step: float = 0.05,
    seed: int = 0,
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
        iterations: LM iterations (each: one Jacobian pass, one trial render).
        mask_weight: weight of the opacity residual (0: colour only; ignored without masks).
        dilate, rays_per_view: the rays of each view (see :func:`_view_pixels`); fixed for the whole run.
        views_per_batch: views rendered together (memory: ``views_per_batch * rays_per_view`` rays with graph).
        damping: initial ``lambda``.
        max_step: steps whose largest twist component exceeds this are scaled down to it (radians; units of
            ``translation_scale``).
        seed: seeds the ray subsets.
    """
    n = len(views)
    if c2w.shape != (n, 4, 4):
        raise ValueError(f"levenberg_marquardt_poses: c2w must be ({n}, 4, 4) for {n} views, got {tuple(c2w.shape)}")
    if iterations < 0 or views_per_batch < 1 or not damping > 0 or not max_step > 0:
        raise ValueError(
            "levenberg_marquardt_poses: need iterations >= 0, views_per_batch >= 1, damping > 0 and max_step > 0"
        )
    kw = _lm_render_kw(render_kw)
    dtype = c2w.dtype
    bg = torch.tensor(views.background, dtype=dtype)
    batches = _fixed_batches(views, dtype, dilate=dilate, rays_per_view=rays_per_view, views_per_batch=views_per_batch,
                             mask_weight=mask_weight, seed=seed)
    pivot = torch.as_tensor(pivot, dtype=dtype)
    poses = c2w.detach().clone()
    lam = torch.full((n,), float(damping), dtype=torch.float64)
    res = LMResult(c2w=poses)

    def render(b: _Batch, P: Tensor, grad: bool):
        return _render_residual(field_fn, views, b, P, bg, kw, pivot, translation_scale, grad)

    with _frozen(field_fn):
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
                step = step * (max_step / big.clamp_min(max_step))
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
class PolishResult:
    """Outcome of :func:`polish_poses`: the final poses, each round's LM result, each refit's training result."""

    c2w: Tensor
    rounds: list[LMResult]
    refits: list


def polish_poses(
    field,
    views: ViewDataset,
    c2w: Tensor,
    *,
    pivot: Tensor,
    translation_scale: float,
    render_kw: dict,
    rounds: int = 2,
    lm_iterations: int = 6,
    field_steps: int = 400,
    field_lr: float = 2e-3,
    rays_per_view: int | None = 1024,
    mask_weight: float = 1.0,
    seed: int = 0,
    **train_kw,
) -> PolishResult:
    """Alternate :func:`levenberg_marquardt_poses` with field training at the poses it found (``rounds`` LM
    rounds, ``field_steps`` of :func:`codesign.optim.train.train_field` at ``field_lr`` between them), after
    :func:`codesign.pose.joint.train_joint`. ``train_kw`` go to ``train_field`` (``batch_rays``, ``n_samples``,
    ``occupancy``, ``random_background``, ...); ``field`` is trained in place.

    Measured (``bench_pose.py``, 100 views at 128 px, BARF noise 0.15, after :func:`train_joint`): mean rotation
    error 2.75 -> 2.39 -> 2.33 deg over two rounds of 6 iterations (~160 s each on 2 cores). What it does not
    fix is a can's spin: a field fitted to cameras spun by a few degrees each learns the label's print blurred,
    and then pins no camera's spin (64 px, 24 views, cameras spun by N(0, 3 deg) about the can's axis, a field
    trained at those poses: LM takes their spread of 3.49 deg only to 3.33 deg). :func:`cross_fit_poses` does
    better (module docs).
    """
    from codesign.optim.train import train_field

    if rounds < 1 or field_steps < 0:
        raise ValueError(f"polish_poses: need rounds >= 1 and field_steps >= 0, got {rounds}, {field_steps}")
    taken = {"steps", "lr", "lr_decay", "mask_loss_weight", "ray_transform", "extra_param_groups"}
    bad = sorted(taken & set(train_kw))
    if bad:
        raise ValueError(f"polish_poses: {', '.join(bad)} are set by polish_poses, not as keywords")
    poses = c2w.detach().clone()
    lms, refits = [], []
    for k in range(int(rounds)):
        if k > 0 and field_steps > 0:
            ds = views.subset(list(range(len(views))))
            ds.c2w = poses.to(views.c2w.dtype)
            refits.append(train_field(field, ds, steps=int(field_steps), lr=field_lr, lr_decay=0.5,
                                      mask_loss_weight=mask_weight, seed=seed + k, **train_kw))
        out = levenberg_marquardt_poses(field, views, poses, pivot=pivot, translation_scale=translation_scale,
                                        render_kw=render_kw, iterations=lm_iterations, rays_per_view=rays_per_view,
                                        mask_weight=mask_weight, seed=seed + k)
        poses = out.c2w
        lms.append(out)
    return PolishResult(c2w=poses, rounds=lms, refits=refits)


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
        however well the optimiser converges. Measured (``bench_pose.py --parts ident``: default can, 100 views
        at 128 px, each camera at its true pose against a field trained on the other half at the true poses):
        median margin 0.60 below 55 deg elevation (lowest tenth 0.30) and the best turn 0.2 deg from the truth
        on average; above 55 deg, median 0.08 (lowest tenth 0.014) and the best turn 2.6 deg away. At refined
        poses the margin ranks the bad cameras (Spearman -0.39 against their errors), where the Cramer-Rao
        bound of :func:`pose_information` does not (+0.15).
        """
        off = self.offsets_deg.to(self.losses.dtype)
        if not window_deg > 0 or float(off.max() - off.min()) <= 2 * float(window_deg):
            raise ValueError(f"margin: window_deg must be > 0 and leave candidates outside +-{window_deg} deg of the "
                             f"best (the search spans {float(off.min()):g}..{float(off.max()):g} deg)")
        best, arg = self.losses.min(-1)
        far = (off[None, :] - off[arg][:, None]).abs() >= float(window_deg)
        rival = torch.where(far, self.losses, torch.full_like(self.losses, float("inf"))).min(-1).values
        return rival / best.clamp_min(torch.finfo(best.dtype).tiny) - 1.0


def turn_about_axis(c2w: Tensor, angle: Tensor, axis: Tensor, pivot: Tensor) -> Tensor:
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
    axis=(0.0, 0.0, 1.0),
    span_deg: float = 25.0,
    step_deg: float = 1.0,
    min_gain: float = 0.03,
    rays_per_view: int | None = 1024,
    mask_weight: float = 1.0,
    dilate: int | None = 4,
    offsets_per_batch: int = 8,
    seed: int = 0,
) -> SpinSearchResult:
    """Orbit each camera about the object's ``axis`` through ``pivot`` to the angle where the frozen field best
    explains its image: an exhaustive 1-D search over ``[-span_deg, span_deg]`` in ``step_deg`` steps.

    For an object that is nearly symmetric about an axis (a can), the turn about that axis is the pose error
    that local refinement cannot remove once it exceeds the width of the print's basin: a camera that sees
    mostly the can's ringed lid keeps a spin error of 15-20 deg through joint training and LM. The search
    scores every candidate on the same rays (colour and opacity-vs-mask residuals as in
    :func:`levenberg_marquardt_poses`, forward passes only) and takes the best one only if it lowers the
    camera's loss by more than the fraction ``min_gain``; otherwise the camera stays where it is. Follow it
    with :func:`levenberg_marquardt_poses` for the remaining sub-step error. Against a field that has seen the
    camera the search finds the pose it was trained at (:func:`cross_fit_poses` gives it one that has not).
    """
    n = len(views)
    if c2w.shape != (n, 4, 4):
        raise ValueError(f"search_spin: c2w must be ({n}, 4, 4) for {n} views, got {tuple(c2w.shape)}")
    if not (span_deg > 0 and step_deg > 0 and min_gain >= 0 and offsets_per_batch >= 1):
        raise ValueError("search_spin: need span_deg > 0, step_deg > 0, min_gain >= 0 and offsets_per_batch >= 1")
    kw = {k: v for k, v in render_kw.items() if k not in ("perturb", "early_stop_eps", "background", "ndc")}
    dtype = c2w.dtype
    bg = torch.tensor(views.background, dtype=dtype)
    pivot = torch.as_tensor(pivot, dtype=dtype)
    axis = torch.as_tensor(axis, dtype=dtype)
    k = int(round(span_deg / step_deg))
    offsets = torch.arange(-k, k + 1, dtype=torch.float64) * float(step_deg)
    gen = torch.Generator().manual_seed(int(seed))
    losses = torch.zeros(n, offsets.numel(), dtype=torch.float64)
    with _frozen(field_fn), torch.no_grad():
        for i in range(n):
            pix = _view_pixels(views, i, dilate, rays_per_view, gen)
            for s0 in range(0, offsets.numel(), int(offsets_per_batch)):
                off = offsets[s0:s0 + int(offsets_per_batch)]
                P = turn_about_axis(c2w[i].expand(off.numel(), 4, 4), torch.deg2rad(off), axis, pivot)
                b = _Batch(views, [i] * off.numel(), [pix] * off.numel(),
                           mask_weight if views.masks is not None else 0.0, dtype)
                r, _ = _render_residual(field_fn, views, b, P, bg, kw, pivot, 1.0, False)
                losses[i, s0:s0 + off.numel()] = b.per_view_loss(r).to(torch.float64)
    here = losses[:, k]
    best, arg = losses.min(-1)
    take = best < (1.0 - float(min_gain)) * here
    turn = torch.where(take, offsets[arg], torch.zeros_like(here))
    out = turn_about_axis(c2w.detach(), torch.deg2rad(turn), axis, pivot)
    return SpinSearchResult(c2w=out, turn_deg=turn, offsets_deg=offsets, losses=losses)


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
    mask_weight: float = 1.0,
    dilate: int | None = 4,
    rays_per_view: int | None = 4096,
    views_per_batch: int = 8,
    seed: int = 0,
) -> PoseInformation:
    """Each camera's pose uncertainty given the frozen field: the Gauss-Newton (Cramer-Rao) covariance
    ``noise * (J^T J)^-1`` of its twist, from the residuals and Jacobians of :func:`levenberg_marquardt_poses`.

    A camera whose image does not change along some direction gets a standard deviation orders of magnitude
    above the others along it (tested: an ellipsoid coloured by height only, spin about its axis ~7000 deg
    against 0.14-0.21 deg for a textured blob; :meth:`PoseInformation.weakest_rotation_axis` is that axis).
    The bound takes the field as exact and the residuals as independent noise, so it is a floor: the joint
    problem, where the field can also move, pins poses less. Score cameras against a field that has not seen
    them (a :func:`cross_fit_poses` fold's field): against the field a camera was trained with, the bound
    measures how sharply that field memorised its pose (on the default can's 100 views, a median 0.017 deg for
    every camera, lid views included). Even against fields trained on the other half of the cameras, the default
    can's bound is 0.024 deg (median) for cameras below 55 deg elevation and 0.027 deg above, about the can's
    axis (``|z|`` 0.999), while LM against such a true-pose field gets the former to 0.38 deg only and leaves
    the lid views at 5.6 deg: there the error is set by the field's model error and the loss's local minima,
    not by pixel noise. Read the values as a ranking and the axis as the weak direction, not as error bars;
    the residual variance (``noise``) against a field that did not see the camera compares two sets of poses
    (``benchmarks/bench_pose.py --parts ident``). Arguments as :func:`levenberg_marquardt_poses`.
    """
    n = len(views)
    if c2w.shape != (n, 4, 4):
        raise ValueError(f"pose_information: c2w must be ({n}, 4, 4) for {n} views, got {tuple(c2w.shape)}")
    if views_per_batch < 1:
        raise ValueError(f"pose_information: views_per_batch must be >= 1, got {views_per_batch}")
    dtype = c2w.dtype
    bg = torch.tensor(views.background, dtype=dtype)
    pivot = torch.as_tensor(pivot, dtype=dtype)
    H = torch.zeros(n, 6, 6, dtype=torch.float64)
    sq = torch.zeros(n, dtype=torch.float64)
    rays = torch.zeros(n, dtype=torch.long)
    channels = 3
    with _frozen(field_fn):
        for b in _fixed_batches(views, dtype, dilate=dilate, rays_per_view=rays_per_view,
                                views_per_batch=views_per_batch, mask_weight=mask_weight, seed=seed):
            r, per_ray = _render_residual(field_fn, views, b, c2w.detach()[b.idx], bg, _lm_render_kw(render_kw), pivot,
                                          translation_scale, True)
            H[b.idx], _, sq[b.idx] = _normal_equations(b, r, per_ray)
            rays[b.idx] = torch.tensor([p.shape[0] for p in b.pixels])
            channels = r.shape[1]
    noise = sq / (rays.to(torch.float64) * channels - 6.0).clamp_min(1.0)
    info = H / noise.clamp_min(1e-30)[:, None, None]
    val, vec = torch.linalg.eigh(info)
    val = val.clamp_min(1e-12 * val[:, -1:].clamp_min(1e-30))
    cov = vec @ torch.diag_embed(1.0 / val) @ vec.transpose(1, 2)
    return PoseInformation(information=info, noise=noise, covariance=cov, rays=rays)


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


def cross_fit_poses(
    make_field,
    views: ViewDataset,
    c2w: Tensor,
    *,
    pivot: Tensor,
    translation_scale: float,
    folds: int = 2,
    rounds: int = 2,
    field_steps: int = 2000,
    field_lr: float = 1e-2,
    lm_iterations: int = 6,
    rays_per_view: int | None = 2048,
    mask_weight: float = 1.0,
    seed: int = 0,
    callback=None,
    spin_axis=None,
    spin_span_deg: float = 25.0,
    spin_rounds: int = 1,
    **train_kw,
) -> CrossFitResult:
    """Refine every camera against a field that never saw it: K-fold cross-fitting of the poses.

    A field trained on a camera memorises that camera's image at whatever pose it is given: the loss of the
    frozen field over small turns of the camera is lowest at the pose it was trained with, so
    :func:`levenberg_marquardt_poses` against it leaves the error where it is. The cameras are split into
    ``folds`` interleaved groups; each round trains, for every fold, a fresh field (``make_field()``,
    ``field_steps`` of :func:`codesign.optim.train.train_field` at ``field_lr``) on the other folds' cameras at
    the current poses, then moves the fold's cameras by LM against it. The fields only ever see other cameras,
    so each camera is pulled toward the consensus of the rest. ``train_kw`` go to ``train_field``
    (``batch_rays``, ``n_samples``, ``occupancy``, ``random_background``, ...). After the last round train the
    final field on all views at ``result.c2w``.

    Measured (default can, 100 views at 128 px, BARF noise 0.15, from the poses after joint training and two
    :func:`polish_poses` rounds; 2 folds, fields of 2000 steps, LM on 2048 rays per view): mean rotation error
    2.33 -> 2.17 -> 2.02 -> 1.92 deg over three rounds (~9.5 min each on 2 cores), up to each camera's spin
    about the can's axis 0.67 -> 0.34 deg and 2.28 -> 1.20 % of the object size. A fourth round with
    :func:`search_spin` first: 1.92 -> 1.46 deg (cameras above 55 deg elevation 5.58 -> 3.22 deg). The whole
    benchmark (``--polish 2 --cross-fit 3 --spin-rounds 2``): 2.28 -> 1.82 -> 1.69 -> 1.63 deg, camera centres
    5.46 -> 3.77 %, modulo spin 0.33 deg / 1.09 %, held-out PSNR 33.61 dB (33.88 with the true poses).

    Args:
        make_field: a callable returning a fresh, untrained field (called ``folds * rounds`` times).
        views: every camera's image and mask.
        c2w: (N, 4, 4) the current poses (e.g. after :func:`codesign.pose.joint.train_joint`).
        pivot, translation_scale: the twist's parametrisation (:func:`levenberg_marquardt_poses`).
        folds: number of groups (>= 2); each field is trained on ``(folds - 1) / folds`` of the cameras.
        rounds: cross-fitting rounds.
        callback: called as ``callback(round, poses)`` after every round.
        spin_axis: an object's axis of (near) symmetry, e.g. ``(0, 0, 1)`` for a can standing on z: in the
            first ``spin_rounds`` rounds every fold's cameras are first orbited about it by
            :func:`search_spin` (``+-spin_span_deg``) against the fold's field, then refined by LM.
    """
    from codesign.optim.train import train_field

    n = len(views)
    if c2w.shape != (n, 4, 4):
        raise ValueError(f"cross_fit_poses: c2w must be ({n}, 4, 4) for {n} views, got {tuple(c2w.shape)}")
    if not 2 <= int(folds) <= n:
        raise ValueError(f"cross_fit_poses: folds must be between 2 and the number of views ({n}), got {folds}")
    if rounds < 1 or field_steps < 1:
        raise ValueError(f"cross_fit_poses: need rounds >= 1 and field_steps >= 1, got {rounds}, {field_steps}")
    taken = {"steps", "lr", "mask_loss_weight", "ray_transform", "extra_param_groups"}
    bad = sorted(taken & set(train_kw))
    if bad:
        raise ValueError(f"cross_fit_poses: {', '.join(bad)} are set by cross_fit_poses, not as keywords")
    train_kw.setdefault("progress", False)
    groups = [list(range(k, n, int(folds))) for k in range(int(folds))]
    poses = c2w.detach().clone()
    out = CrossFitResult(c2w=poses, folds=groups, rounds=[], fold_psnr=[])
    for r in range(int(rounds)):
        lms, psnrs = [], []
        new = poses.clone()
        for k, held in enumerate(groups):
            seen = [i for i in range(n) if i % int(folds) != k]
            ds = views.subset(seen)
            ds.c2w = poses[seen].to(views.c2w.dtype)
            field = make_field()
            res = train_field(field, ds, steps=int(field_steps), lr=field_lr, mask_loss_weight=mask_weight,
                              seed=seed + 1000 * r + k, **train_kw)
            rkw = {key: res.render_kwargs[key] for key in ("near", "far", "aabb", "n_samples") if key in res.render_kwargs}
            start, held_views = poses[held], views.subset(held)
            if spin_axis is not None and r < int(spin_rounds):
                found = search_spin(field, held_views, start, pivot=pivot, axis=spin_axis,
                                    span_deg=spin_span_deg, mask_weight=mask_weight, seed=seed + r,
                                    render_kw={**rkw, "occupancy": res.render_kwargs.get("occupancy")})
                start = found.c2w
                out.searches.append(found)
            lm = levenberg_marquardt_poses(field, held_views, start, pivot=pivot,
                                           translation_scale=translation_scale, render_kw=rkw,
                                           iterations=lm_iterations, rays_per_view=rays_per_view,
                                           mask_weight=mask_weight, seed=seed + r)
            new[held] = lm.c2w
            lms.append(lm)
            psnrs.append(float(res.psnr))
        poses = new
        out.rounds.append(lms)
        out.fold_psnr.append(psnrs)
        if callback is not None:
            callback(r, poses)
    out.c2w = poses
    return out
