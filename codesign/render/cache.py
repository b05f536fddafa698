"""Cached frozen geometry for colour-only co-design: render a frame once, then only evaluate the perturbation.

In colour mode the base density never changes, so per frame the sample positions ``x_i``, their compositing
weights ``w_i`` and the base colours ``c_i`` are fixed. The cache keeps, per ray of the frame's box, the
samples with ``w_i > weight_eps`` (at most ``max_per_ray`` of the heaviest), folds the dropped ones into a
constant residual, and stores the opacity ``α = Σ_i w_i`` (all samples). Each step then costs one perturbation
evaluation per kept sample::

    C = Σ_{kept} w_i · apply_delta(c_i, Δ(x_i)) + Σ_{dropped} w_i c_i          (premultiplied)
    I = composite(C, α, background)                                           (see render/composite.py)

The only error against a full re-render of ``base + Δ`` is the change Δ would have made at the dropped
samples: per channel at most ``Σ_dropped w_i`` (``apply_delta`` moves a colour by at most 1), and
:func:`cache_vs_full` measures it. Everything here is built under ``torch.no_grad()``; at render time the
gradient reaches the perturbation's parameters through ``Δ(x_i)`` only.

Example (with ``base`` a field and ``pert`` a :class:`~codesign.fields.perturbation.PerturbationField`)::

    cache = FrameCache.build(base, frame, aabb=aabb, renderer_kwargs={"n_samples": 64})
    out = cache.render(pert.delta_rgb)      # out.image (H, W, 3), differentiable in pert's parameters
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Callable

import torch
from jaxtyping import Float
from torch import Tensor

from codesign.geometry.camera import invert_pose, pixel_rays
from codesign.render.composite import (
    CompositeMode,
    PixelBox,
    box_pixels,
    composite_patch,
    object_box,
    render_frame,
)

__all__ = ["FrameCache", "CachedRender", "cache_vs_full"]

DeltaFn = Callable[[Tensor], Tensor]

_BUILD_CHUNK = 2**14
"""Rays :meth:`FrameCache.build` renders at once."""


def _apply_delta_fn() -> Callable[[Tensor, Tensor], Tensor]:
    """The colour update the cache applies (the one :class:`~codesign.fields.perturbation.PerturbedField` uses).

    Imported lazily: render/ takes fields as callables and does not import fields/ at module import time.
    """
    from codesign.fields.perturbation import apply_delta

    return apply_delta


@dataclass
class CachedRender:
    """One cached render: the composite and the Δ at the kept samples (for budget terms)."""

    image: Tensor  # (H, W, 3)
    rgb: Tensor  # (h, w, 3) premultiplied
    opacity: Tensor  # (h, w)
    delta: Tensor  # (M, 3) Δrgb at kept samples
    weights: Tensor  # (M,) their compositing weights
    box: PixelBox
    empty: bool
    patch: Tensor | None = None  # (h, w, 3) the composite inside ``box`` (``image[box.slices]``, same graph)


@dataclass
class FrameCache:
    """Frozen-geometry cache of one frame (see module doc). Build with :meth:`build`."""

    box: PixelBox
    background: Tensor  # (H, W, 3)
    mask: Tensor | None
    mode: CompositeMode
    points: Tensor  # (M, 3) kept sample positions, object frame
    weights: Tensor  # (M,)
    rgb_base: Tensor  # (M, 3)
    ray: Tensor  # (M,) long, box-pixel index (row-major) of each kept sample
    residual: Tensor  # (R, 3) premultiplied colour of dropped samples
    opacity: Tensor  # (R,)
    n_samples_total: int
    dropped_weight_max: float  # max over rays of Σ_dropped w: the per-channel error bound

    @property
    def empty(self) -> bool:
        return self.box.empty or self.points.shape[0] == 0 and bool((self.opacity == 0).all())

    @staticmethod
    @torch.no_grad()
    def build(
        base_fn: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]],
        frame,
        *,
        aabb: Float[Tensor, "2 3"],
        renderer_kwargs: dict | None = None,
        weight_eps: float = 1e-4,
        max_per_ray: int | None = None,
        mode: CompositeMode = "opacity",
    ) -> "FrameCache":
        """Render ``frame`` with the frozen base field once and keep the samples that matter: float32, the
        pixels of :func:`~codesign.render.composite.object_box` (as :func:`render_frame`), rays in chunks of
        :data:`_BUILD_CHUNK`.

        Args:
            base_fn: the base field callable (its density defines the geometry; it must not change later).
            frame: a :class:`codesign.data.types.Frame`.
            aabb: (2, 3) object box.
            renderer_kwargs: :class:`~codesign.render.renderer.RenderSettings` keywords (``n_samples``,
                ``n_importance``, ``near``, ``far``, ``early_stop_eps``, ``occupancy`` ...); no jitter is used.
            weight_eps: keep samples with weight above this.
            max_per_ray: keep at most this many (the heaviest) per ray; None keeps all above ``weight_eps``.
            mode: compositing mode used at render time.
        """
        from codesign.render.renderer import RenderSettings, render_rays

        if weight_eps < 0:
            raise ValueError(f"weight_eps must be >= 0, got {weight_eps}")
        kw = {"near": 0.0, "far": 1e3, **(renderer_kwargs or {}), "raw_noise_std": 0.0}
        dtype, chunk = torch.float32, _BUILD_CHUNK
        device = frame.background.device
        bg = frame.background.to(dtype)
        box = object_box(frame.K, frame.obj2cam, aabb)
        empty_mask = mode == "mask" and (frame.mask is None or float(frame.mask.sum()) <= 0)
        if box.empty or empty_mask:
            z = torch.zeros(0, dtype=dtype, device=device)
            return FrameCache(PixelBox(0, 0, 0, 0), bg, frame.mask, mode, z.reshape(0, 3), z, z.reshape(0, 3),
                              z.long(), z.reshape(0, 3), z, 0, 0.0)
        c2w = invert_pose(frame.obj2cam.to(device=device, dtype=dtype))
        aabb_t = torch.as_tensor(aabb, dtype=dtype, device=device)
        settings = RenderSettings(aabb=aabb_t, **kw)
        o, d = pixel_rays(frame.K, c2w, box_pixels(box, dtype=dtype, device=device).reshape(-1, 2))
        pts, ws, cols, rays, resid, alphas = [], [], [], [], [], []
        n_total = 0
        drop_max = 0.0
        for r0 in range(0, o.shape[0], chunk):
            oc, dc = o[r0 : r0 + chunk], d[r0 : r0 + chunk]
            out = render_rays(oc, dc, base_fn, settings, return_samples=True)
            t, w = out["t"], out["weights"]
            n_total += int(w.numel())
            mids = 0.5 * (t[:, 1:] + t[:, :-1])
            keep = w > weight_eps
            if max_per_ray is not None and max_per_ray < w.shape[1]:
                top = w.topk(max_per_ray, dim=1).indices
                sel = torch.zeros_like(keep).scatter_(1, top, True)
                keep &= sel
            ri, si = keep.nonzero(as_tuple=True)
            x = oc[ri] + dc[ri] * mids[ri, si][:, None]
            c = base_fn(x, dc[ri] / dc[ri].norm(dim=-1, keepdim=True))[1].to(dtype) if ri.numel() else x
            wk = w[ri, si]
            # Residual: the renderer's colour minus the kept samples' share (exactly the dropped samples).
            kept_rgb = torch.zeros_like(out["rgb"]).index_add_(0, ri, wk[:, None] * c)
            resid.append(out["rgb"] - kept_rgb)
            alphas.append(out["opacity"])
            kept_w = torch.zeros_like(out["opacity"]).index_add_(0, ri, wk)
            drop_max = max(drop_max, float((out["opacity"] - kept_w).clamp_min(0).max()))
            pts.append(x)
            ws.append(wk)
            cols.append(c)
            rays.append(ri + r0)
        return FrameCache(
            box, bg, frame.mask, mode, torch.cat(pts), torch.cat(ws), torch.cat(cols), torch.cat(rays),
            torch.cat(resid), torch.cat(alphas), n_total, drop_max,
        )

    @property
    def n_kept(self) -> int:
        return int(self.points.shape[0])

    def cropped(self, window: PixelBox) -> "FrameCache":
        """This cache cut to ``window`` (a box in the frame's pixels), in the window's coordinates: the background
        (and mask) become the window's pixels, and the rays of the rendered box outside it are dropped (with
        their samples). Renders of the result equal the window's pixels of this cache's renders."""
        b = self.box
        nb = PixelBox(max(b.u0, window.u0), max(b.v0, window.v0), min(b.u1, window.u1), min(b.v1, window.v1))
        dev = self.ray.device
        rows, cols = torch.arange(b.v0, b.v1, device=dev), torch.arange(b.u0, b.u1, device=dev)
        keep = (((rows >= nb.v0) & (rows < nb.v1))[:, None] & ((cols >= nb.u0) & (cols < nb.u1))[None, :]).reshape(-1)
        index = torch.cumsum(keep.long(), 0) - 1  # old box pixel -> its index in the cut box
        s = keep[self.ray]
        rs, cs = window.slices
        return replace(self, box=PixelBox(nb.u0 - window.u0, nb.v0 - window.v0, nb.u1 - window.u0, nb.v1 - window.v0),
                       background=self.background[rs, cs], mask=None if self.mask is None else self.mask[rs, cs],
                       points=self.points[s], weights=self.weights[s], rgb_base=self.rgb_base[s],
                       ray=index[self.ray[s]], residual=self.residual[keep], opacity=self.opacity[keep])

    def render(self, delta_fn: DeltaFn) -> CachedRender:
        """Composite with the colour change ``delta_fn(x (M, 3)) -> Δrgb (M, 3)`` applied at the kept samples."""
        if self.box.empty:
            z = self.points.new_zeros
            return CachedRender(self.background.clone(), z(0, 0, 3), z(0, 0), z(0, 3), z(0), self.box, True)
        apply_delta = _apply_delta_fn()
        delta = delta_fn(self.points)
        if delta.shape != self.points.shape:
            raise ValueError(f"delta_fn must return (M, 3) = {tuple(self.points.shape)}, got {tuple(delta.shape)}")
        c = apply_delta(self.rgb_base, delta.to(self.rgb_base.dtype))
        rgb = self.residual.index_add(0, self.ray, self.weights[:, None] * c)
        h, w = self.box.height, self.box.width
        rgb, alpha = rgb.reshape(h, w, 3), self.opacity.reshape(h, w)
        patch = composite_patch({"rgb": rgb, "opacity": alpha}, self.background, self.box, mode=self.mode,
                                mask=self.mask)
        image = self.background.to(patch.dtype).clone()
        image[self.box.slices] = patch
        return CachedRender(image, rgb, alpha, delta, self.weights, self.box, False, patch)


def _timed(fn, repeats: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def cache_vs_full(
    base_fn,
    perturbation,
    frame,
    *,
    aabb: Float[Tensor, "2 3"],
    renderer_kwargs: dict | None = None,
    weight_eps: tuple[float, ...] = (1e-2, 1e-3, 1e-4, 1e-5),
    repeats: int = 3,
) -> list[dict[str, float]]:
    """Measure the cache against a full re-render of ``base + perturbation`` for each ``weight_eps``.

    ``perturbation`` is a colour-mode :class:`~codesign.fields.perturbation.PerturbationField` (the full render
    uses :class:`~codesign.fields.perturbation.PerturbedField`); both composite in ``"opacity"`` mode, the cache
    keeps every sample above ``weight_eps``. Times are the best of ``repeats`` runs of one step (forward and
    ``image.sum().backward()``); the cache build is timed separately.

    Returns one row per ``weight_eps``: ``weight_eps, kept_samples, total_samples, max_abs_err, mean_abs_err``
    (over the image, in [0, 1] units; the goal is max ≤ 1/255), ``bound`` (the cache's own error bound),
    ``t_full_s, t_cache_s, t_build_s, speedup``.
    """
    from codesign.fields.perturbation import PerturbedField

    if getattr(perturbation, "mode", "colour") != "colour":
        raise ValueError("the geometry cache is for colour-only perturbations; got mode " + repr(perturbation.mode))
    field = PerturbedField(base_fn, perturbation)
    params = [p for p in perturbation.parameters() if p.requires_grad]

    def _step(fn):
        for p in params:
            p.grad = None
        img = fn()
        if img.requires_grad:
            img.sum().backward()
        return img.detach()

    def full():
        return render_frame(field, frame, aabb=aabb, renderer_kwargs=renderer_kwargs).image

    t_full, ref = _timed(lambda: _step(full), repeats)
    rows = []
    for eps in weight_eps:
        t_build, cache = _timed(
            lambda: FrameCache.build(base_fn, frame, aabb=aabb, renderer_kwargs=renderer_kwargs, weight_eps=eps), 1)
        t_cache, img = _timed(lambda: _step(lambda: cache.render(perturbation.delta_rgb).image), repeats)
        err = (img - ref).abs()
        rows.append({
            "weight_eps": float(eps), "kept_samples": float(cache.n_kept), "total_samples": float(cache.n_samples_total),
            "max_abs_err": float(err.max()), "mean_abs_err": float(err.mean()), "bound": cache.dropped_weight_max,
            "t_full_s": t_full, "t_cache_s": t_cache, "t_build_s": t_build, "speedup": t_full / max(t_cache, 1e-12),
        })
    return rows
