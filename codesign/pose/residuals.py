"""The residuals of cameras against a frozen field, shared by the second-order pose steps
(:mod:`codesign.pose.gauss_newton`) and the spin search (:mod:`codesign.pose.spin`).

For a camera the residuals are ``r = [rgb - image, sqrt(mask_weight) (opacity - mask)]`` per ray, for the rays
of every pixel of the view's mask box (grown by :data:`MASK_BOX_DILATE` pixels) or a seeded subset of
``rays_per_view`` of them (:func:`view_pixels`); :class:`RayBatch` holds a group of views' rays and targets, and
:func:`render_residuals` renders them at given poses, optionally through a per-ray
:class:`~codesign.pose.refine.PoseRefiner` whose twists the residuals are then differentiable in (every ray has its
own copy of its view's twist, so the summed gradient is the per-ray Jacobian).
"""

from __future__ import annotations

import torch
from torch import Tensor

from codesign.data.types import ViewDataset
from codesign.geometry.camera import pixel_rays
from codesign.pose.refine import PoseRefiner, mask_box
from codesign.render.renderer import RenderSettings, render_rays

__all__ = ["MASK_BOX_DILATE", "VIEWS_PER_BATCH", "RayBatch", "render_residuals", "view_pixels"]

MASK_BOX_DILATE = 4
"""Pixels each view's mask box is grown by for the rays of its residuals (:func:`view_pixels`)."""
VIEWS_PER_BATCH = 8
"""Views (or candidate poses of one view) rendered together; memory: that many views' rays (with graph in LM)."""


def view_pixels(views: ViewDataset, i: int, rays_per_view: int | None, gen) -> Tensor:
    """(P, 2) integer (u, v) pixels of view ``i``: its mask box grown by :data:`MASK_BOX_DILATE` (or the whole
    image without masks), at most ``rays_per_view`` of them drawn with the generator ``gen``."""
    h, w = views.images.shape[1:3]
    u0, v0, u1, v1 = (0, 0, w, h) if views.masks is None else mask_box(views.masks[i], MASK_BOX_DILATE)
    vv, uu = torch.meshgrid(torch.arange(v0, v1), torch.arange(u0, u1), indexing="ij")
    pix = torch.stack([uu.reshape(-1), vv.reshape(-1)], -1)
    if rays_per_view is not None and pix.shape[0] > rays_per_view:
        pix = pix[torch.randperm(pix.shape[0], generator=gen)[:rays_per_view]]
    return pix


class RayBatch:
    """The fixed rays of a group of views: pixels, targets, and their camera index.

    Args:
        views: the images (and masks) the targets are read from, and the intrinsics of the rays.
        idx: the views of the group (a view may appear more than once, e.g. once per candidate pose).
        pixels: per entry of ``idx`` its (P_j, 2) integer (u, v) pixels (:func:`view_pixels`).
        mask_weight: weight of the opacity-vs-mask residual (0, or no masks: colour only).
        dtype: of the targets.

    Attributes:
        view: (R,) each ray's position in ``idx``; target: (R, 3 or 4) colour (and weighted mask) targets.
    """

    def __init__(self, views: ViewDataset, idx: list[int], pixels: list[Tensor], mask_weight: float, dtype) -> None:
        self.views, self.idx, self.pixels = views, idx, pixels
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

    def rays(self, c2w: Tensor) -> tuple[Tensor, Tensor]:
        """Origins and directions (R, 3) of the batch's rays through pixel centres, ``c2w`` (m, 4, 4) one per entry."""
        os_, ds_ = [], []
        for j, (i, p) in enumerate(zip(self.idx, self.pixels)):
            o, d = pixel_rays(self.views.intrinsics[i], c2w[j], pixels=p.to(c2w.dtype) + 0.5)
            os_.append(o)
            ds_.append(d)
        return torch.cat(os_), torch.cat(ds_)

    def residual(self, out: dict) -> Tensor:
        """(R, 3 or 4) rendered minus target: colour, and ``sqrt(mask_weight)`` (opacity - mask) with masks."""
        pred = out["rgb"]
        if self.with_mask:
            pred = torch.cat([pred, self.sqrt_w * out["opacity"][:, None]], -1)
        return pred - self.target

    def per_view_loss(self, r: Tensor) -> Tensor:
        """(m,) mean squared residual of each entry's rays (summed over channels)."""
        sq = (r.detach() ** 2).sum(-1)
        n = len(self.idx)
        return torch.zeros(n, dtype=sq.dtype).index_add_(0, self.view, sq) / torch.bincount(self.view, minlength=n).to(sq.dtype)


def render_residuals(field_fn, b: RayBatch, P: Tensor, bg: Tensor, kw: dict, pivot: Tensor, translation_scale: float,
                     grad: bool):
    """Residuals (R, C) of batch ``b`` at poses ``P`` (m, 4, 4), rendered over the colour ``bg`` with the
    :class:`RenderSettings` keywords ``kw`` (no early stop); and with ``grad`` the per-ray refiner (about ``pivot``,
    translation in units of ``translation_scale``) whose ``delta`` they depend on, else ``None`` (no graph)."""
    o, d = b.rays(P)
    if not grad:
        with torch.no_grad():
            return b.residual(render_rays(o, d, field_fn, RenderSettings(background=bg, early_stop_eps=0.0, **kw))), None
    per_ray = PoseRefiner(o.shape[0], mode="camera", poses=P[b.view], pivot=pivot,
                          translation_scale=translation_scale).to(P.dtype)
    o2, d2 = per_ray(torch.arange(o.shape[0]), o, d)
    return b.residual(render_rays(o2, d2, field_fn, RenderSettings(background=bg, early_stop_eps=0.0, **kw))), per_ray
