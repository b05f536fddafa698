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

__all__ = ["LMResult", "PolishResult", "levenberg_marquardt_poses", "polish_poses"]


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
    kw = {k: v for k, v in render_kw.items() if k not in ("perturb", "early_stop_eps", "background", "occupancy", "ndc")}
    dtype = c2w.dtype
    bg = torch.tensor(views.background, dtype=dtype)
    gen = torch.Generator().manual_seed(int(seed))
    pix = [_view_pixels(views, i, dilate, rays_per_view, gen) for i in range(n)]
    groups = [list(range(s, min(s + views_per_batch, n))) for s in range(0, n, views_per_batch)]
    batches = [_Batch(views, g, [pix[i] for i in g], mask_weight if views.masks is not None else 0.0, dtype) for g in groups]
    pivot = torch.as_tensor(pivot, dtype=dtype)
    poses = c2w.detach().clone()
    lam = torch.full((n,), float(damping), dtype=torch.float64)
    res = LMResult(c2w=poses)

    def render(b: _Batch, P: Tensor, grad: bool):
        o, d = b.rays(views, P)
        if not grad:
            with torch.no_grad():
                return b.residual(render_rays(o, d, field_fn, background=bg, early_stop_eps=0.0, **kw)), None
        per_ray = PoseRefiner(o.shape[0], mode="camera", poses=P[b.view], pivot=pivot,
                              translation_scale=translation_scale).to(dtype)
        o2, d2 = per_ray(torch.arange(o.shape[0]), o, d)
        return b.residual(render_rays(o2, d2, field_fn, background=bg, early_stop_eps=0.0, **kw)), per_ray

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
                J = torch.empty(r.shape[0], r.shape[1], 6, dtype=torch.float64)
                for k in range(r.shape[1]):
                    (g,) = torch.autograd.grad(r[:, k].sum(), per_ray.delta, retain_graph=k + 1 < r.shape[1])
                    J[:, k] = g.to(torch.float64)
                rr = r.detach().to(torch.float64)
                m = len(b.idx)
                H = torch.zeros(m, 6, 6, dtype=torch.float64).index_add_(0, b.view, J.transpose(1, 2) @ J)
                gvec = torch.zeros(m, 6, dtype=torch.float64).index_add_(0, b.view, (J.transpose(1, 2) @ rr[..., None])[..., 0])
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
    trained at those poses: LM takes their spread of 3.49 deg only to 3.33 deg).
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
