"""Render rays and images of a radiance field given as a callable.

``field_fn(x (N, 3), d (N, 3) unit) -> (sigma (N,) >= 0, rgb (N, 3))``. The renderer never imports
:mod:`codesign.fields`: "base + perturbation" or a pose-corrected field is just another callable.

Pipeline per ray: stratified bins on ``[near, far]`` clipped to the AABB → samples at bin centres → samples
in empty occupancy cells (and, with ``early_stop_eps > 0``, samples behind an already opaque prefix of the ray)
are dropped → the field is evaluated on the remaining samples only, packed into one (N, 3) batch → densities
and colours are scattered back into the dense (R, S) layout (zeros where dropped) → log-space compositing
(:func:`codesign.render.volrend.composite`). The knobs shared by :func:`render_rays` and :func:`render_image`
(bounds, samples, occupancy, background, thresholds) are one frozen :class:`RenderSettings`. A field that
exposes ``feature(x) -> (sigma, feat)`` and ``rgb(x, d, feat)`` (the grid field) is evaluated in two passes
instead: densities of the kept samples, then colours only where the compositing weight exceeds ``colour_eps``
(see :class:`RenderSettings`); on CPU that path keeps the samples packed and composites them in C++
(:mod:`codesign.render.fused`: the same values and gradients to float32 rounding). With ``n_importance > 0``
a fine pass of the same field resamples by inverse CDF of the coarse weights and both results are returned.

Gradients flow to the field's outputs and to ``origins``/``dirs`` (through ``x = o + t d``); the sample
distances ``t`` and the masks are not differentiated.

Example:
    >>> ball = lambda x, d: (100.0 * (x.norm(dim=-1) < 0.5).to(x), torch.ones_like(x) * 0.5)
    >>> from codesign.geometry.camera import Intrinsics
    >>> K = Intrinsics(fx=20.0, fy=20.0, cx=8.0, cy=8.0, width=16, height=16)
    >>> c2w = torch.eye(4); c2w[2, 3] = 3.0
    >>> aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    >>> out = render_image(ball, K, c2w, RenderSettings(near=0.1, far=6.0, aabb=aabb, n_samples=32))
    >>> tuple(out["rgb"].shape), round(float(out["opacity"][8, 8]), 3)
    ((16, 16, 3), 1.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable, Sequence, no_type_check

import torch
from jaxtyping import Bool, Float
from torch import Tensor
from torch.profiler import record_function

from codesign.geometry.camera import Intrinsics, pixel_grid, pixel_rays
from codesign.geometry.rays import ndc_rays
from codesign.render.contraction import contracted_bins
from codesign.render.fused import SEGMENT, composite_dense, evaluate_split_fused, fused_bins, fused_render_applies
from codesign.render.occupancy import OccupancyGrid
from codesign.render.sampling import bin_midpoints, merge_bins, sample_pdf, stratified_bins
from codesign.render.volrend import add_density_noise, composite, render_weights

__all__ = ["FieldFn", "RenderSettings", "render_rays", "render_image", "splits_colour"]

FieldFn = Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]


@dataclass(frozen=True)
class RenderSettings:
    """How :func:`render_rays` and :func:`render_image` sample, skip and composite (``near``/``far`` required)."""

    near: float | Float[Tensor, "R"]
    """Ray start: a scalar or, for :func:`render_rays`, (R,) per ray; clipped further to ``aabb`` when given.
    With ``ndc``, the NDC near plane."""
    far: float | Float[Tensor, "R"]
    """Ray end, as ``near``."""
    aabb: Float[Tensor, "2 3"] | None = None
    """Box the samples are clipped to (``None``: none)."""
    n_samples: int = 64
    """Stratified (coarse) samples per ray."""
    n_importance: int = 0
    """Extra fine samples per ray: a second pass resamples by inverse CDF of the coarse weights."""
    occupancy: OccupancyGrid | None = None
    """Samples in this grid's empty cells are not evaluated."""
    background: Float[Tensor, "3"] | Float[Tensor, "R 3"] | Float[Tensor, "H W 3"] | None = None
    """Colour (3,) behind the field, per-ray colours (R, 3) for :func:`render_rays` or a full (H, W, 3) image
    for :func:`render_image` (indexed at the rendered pixels); ``None`` is black."""
    raw_noise_std: float = 0.0
    """Density noise (NeRF regulariser, training only), see :mod:`codesign.render.volrend`."""
    early_stop_eps: float = 1e-4
    """Stop evaluating a ray once its transmittance is below this (0 disables); the colour error this
    introduces is at most ``early_stop_eps`` per channel."""
    colour_eps: float = 1e-4
    """With a field that has ``feature(x) -> (sigma, feat)`` and ``rgb(x, d, feat)`` (e.g. ``GridField``),
    densities are evaluated first on all kept samples and colours only where the compositing weight exceeds
    ``max(colour_eps, early_stop_eps)``. Skipped samples get colour 0: the rendered colour is low by at most the
    sum of the skipped weights (each below the threshold), and their colour's share of the density gradient is
    dropped; the densities' own gradient is exact."""
    split_colour: bool | None = None
    """Two-pass evaluation (``colour_eps``): ``None`` detects it, ``False`` forces the single call."""
    contraction_box: Float[Tensor, "2 3"] | None = None
    """An unbounded scene (a contracted field, :mod:`codesign.render.contraction`): the samples run from
    ``near`` to ``far`` unclipped (``aabb`` is ignored), half linear in distance up to where the ray leaves this
    box and half linear in disparity beyond it (:func:`~codesign.render.contraction.contracted_bins`); every
    ray counts as a hit."""
    ndc: bool = False
    """:func:`render_image` only: map the rays to NDC (near plane ``near``) and sample t ∈ [0, 1] without AABB."""

# Samples are evaluated in segments of this many along the ray when early termination is on: after each
# segment, rays whose transmittance fell below ``early_stop_eps`` stop (a segment is the unit of that test).
_SEGMENT = 16


def _log_stop(eps: float) -> float:
    """Optical depth beyond which the transmittance exp(-depth) is below ``eps``."""
    return -math.log(eps)


def _evaluate(
    field_fn: FieldFn,
    origins: Tensor,
    dirs: Tensor,
    view_dirs: Tensor,
    t: Tensor,
    settings: RenderSettings,
    generator: torch.Generator | None,
) -> tuple[Tensor, Tensor, int]:
    """Dense (R, S) densities and (R, S, 3) colours, with the field evaluated only on kept samples."""
    occupancy, raw_noise_std, early_stop_eps = settings.occupancy, settings.raw_noise_std, settings.early_stop_eps
    R, S = t.shape[0], t.shape[1] - 1
    x, keep = _positions(origins, dirs, t, occupancy)
    sig_parts: list[Tensor] = []
    rgb_parts: list[Tensor] = []
    n_eval = 0
    seg = S if early_stop_eps <= 0 else _SEGMENT
    optical = torch.zeros(R, dtype=t.dtype, device=t.device)
    for s0 in range(0, S, seg):
        s1 = min(S, s0 + seg)
        m: Bool[Tensor, "R s"] = keep[:, s0:s1]
        if early_stop_eps > 0 and s0 > 0:
            m = m & (torch.exp(-optical) > early_stop_eps)[:, None]
        sig = torch.zeros((R, s1 - s0), dtype=x.dtype, device=x.device)
        col = torch.zeros((R, s1 - s0, 3), dtype=x.dtype, device=x.device)
        n = int(m.sum())
        if n > 0:
            xs = x[:, s0:s1][m]
            ds = view_dirs[:, None, :].expand(-1, s1 - s0, -1)[m]
            s_val, c_val = field_fn(xs, ds)
            s_val = add_density_noise(s_val.reshape(-1).to(x.dtype), raw_noise_std, generator)
            sig = sig.masked_scatter(m, s_val)
            col = col.masked_scatter(m[..., None].expand(-1, -1, 3), c_val.reshape(-1, 3).to(x.dtype))
            n_eval += n
            if early_stop_eps > 0:
                with torch.no_grad():
                    optical = optical + (sig.detach() * (t[:, s0 + 1 : s1 + 1] - t[:, s0:s1])).sum(-1)
        sig_parts.append(sig)
        rgb_parts.append(col)
    return torch.cat(sig_parts, dim=1), torch.cat(rgb_parts, dim=1), n_eval


def _positions(origins: Tensor, dirs: Tensor, t: Tensor, occupancy: OccupancyGrid | None) -> tuple[Tensor, Tensor]:
    """Sample positions (R, S, 3) at the bin centres and the keep mask (R, S): non-empty bin, occupied cell."""
    R, S = t.shape[0], t.shape[1] - 1
    x = origins[:, None, :] + dirs[:, None, :] * bin_midpoints(t)[..., None]
    with torch.no_grad():
        keep = (t[:, 1:] - t[:, :-1]) > 0
        if occupancy is not None:
            keep &= occupancy.query(x.detach().reshape(-1, 3)).reshape(R, S)
    return x, keep


def splits_colour(field_fn: object) -> bool:
    """Whether a field exposes ``feature(x) -> (sigma, feat)`` and ``rgb(x, d, feat)`` (two-pass rendering)."""
    return callable(getattr(field_fn, "feature", None)) and callable(getattr(field_fn, "rgb", None))


def _evaluate_split(
    field_fn: FieldFn,
    origins: Tensor,
    dirs: Tensor,
    view_dirs: Tensor,
    t: Tensor,
    settings: RenderSettings,
    generator: torch.Generator | None,
) -> tuple[Tensor, Tensor, int, int]:
    """Two passes: densities of every kept sample, then colours only where the compositing weight > ``colour_eps``.

    The density pass runs in segments of :data:`~codesign.render.fused.SEGMENT` samples along the rays; with
    ``early_stop_eps > 0`` a ray's later segments are skipped once its transmittance is below it (their weights
    would be too).
    Colours of skipped samples are 0, so the rendered colour is low by at most the sum of the skipped weights
    per channel (each below the threshold), and the density gradient still flows through the transmittance
    of every evaluated sample.
    """
    occupancy, raw_noise_std, early_stop_eps = settings.occupancy, settings.raw_noise_std, settings.early_stop_eps
    colour_eps = settings.colour_eps
    R, S = t.shape[0], t.shape[1] - 1
    with record_function("render.positions"):
        x, keep = _positions(origins, dirs, t, occupancy)
    deltas = t[:, 1:] - t[:, :-1]
    x_flat = x.reshape(-1, 3)
    sigma = torch.zeros(R * S, dtype=x.dtype, device=x.device)
    rgb = torch.zeros(R * S, 3, dtype=x.dtype, device=x.device)
    seg = S if early_stop_eps <= 0 else SEGMENT
    flats, sigs, feats = [], [], []
    optical = torch.zeros(R, dtype=t.dtype, device=t.device)
    for s0 in range(0, S, seg):
        s1 = min(S, s0 + seg)
        with torch.no_grad():
            m = keep[:, s0:s1]
            if early_stop_eps > 0 and s0 > 0:
                m = m & (optical > _log_stop(early_stop_eps)).logical_not()[:, None]
            rr, cc = torch.nonzero(m, as_tuple=True)
        if rr.numel() == 0:
            continue
        fl = rr * S + (cc + s0)
        with record_function("render.density_pass"):
            s_val, f_val = field_fn.feature(x_flat.index_select(0, fl))  # type: ignore[attr-defined]
        s_val = add_density_noise(s_val.reshape(-1).to(x.dtype), raw_noise_std, generator)
        flats.append(fl)
        sigs.append(s_val)
        feats.append(f_val)
        if early_stop_eps > 0 and s1 < S:
            with torch.no_grad():
                optical = optical.index_add(0, rr, s_val.detach() * deltas.reshape(-1).index_select(0, fl))
    if not flats:
        return sigma.reshape(R, S), rgb.reshape(R, S, 3), 0, 0
    flat = flats[0] if len(flats) == 1 else torch.cat(flats)
    feat = feats[0] if len(feats) == 1 else torch.cat(feats)
    n = int(flat.numel())
    sigma = sigma.index_put((flat,), sigs[0] if len(sigs) == 1 else torch.cat(sigs)).reshape(R, S)
    with torch.no_grad():
        w, _ = render_weights(sigma.detach(), t[:, 1:] - t[:, :-1])
        thr = max(colour_eps, early_stop_eps)
        sel = w.reshape(-1).index_select(0, flat) > thr if thr > 0 else torch.ones_like(flat, dtype=torch.bool)
        pick = torch.nonzero(sel).squeeze(-1)
    n_col = int(pick.numel())
    if n_col > 0:
        cflat = flat.index_select(0, pick)
        ray = torch.div(cflat, S, rounding_mode="floor")
        with record_function("render.colour_pass"):
            c_val = field_fn.rgb(  # type: ignore[attr-defined]
                x_flat.index_select(0, cflat), view_dirs.index_select(0, ray), feat.index_select(0, pick)
            )
        rgb = rgb.index_put((cflat,), c_val.reshape(-1, 3).to(x.dtype))
    return sigma, rgb.reshape(R, S, 3), n, n_col


def render_rays(
    origins: Float[Tensor, "R 3"],
    dirs: Float[Tensor, "R 3"],
    field_fn: FieldFn,
    settings: RenderSettings,
    *,
    view_dirs: Float[Tensor, "R 3"] | None = None,
    perturb: bool = False,
    generator: torch.Generator | None = None,
    return_samples: bool = False,
) -> dict[str, Tensor]:
    """Render a batch of rays.

    Args:
        origins, dirs: (R, 3) rays; ``dirs`` need not be unit (NDC rays are not), distances are in units of
            ``|dirs|``.
        field_fn: the radiance field callable (both passes when ``n_importance > 0``).
        settings: bounds, samples, occupancy, background, thresholds (not ``ndc``: map the rays first).
        view_dirs: unit directions given to the field (defaults to normalised ``dirs``; NDC passes the
            original world directions).
        perturb: jitter the stratified bins (training); ``generator``: its (and the density noise's) random source.
        return_samples: also return ``t`` (R, S+1) bin edges and ``weights`` (R, S) of the last pass.

    Returns:
        dict with ``rgb`` (R, 3), ``depth`` (R,), ``opacity`` (R,), ``n_evals`` (number of field evaluations),
        ``hit`` (R,) whether the ray meets the box, ``n_evals_colour`` (colour evaluations); with
        ``n_importance > 0`` also ``rgb_coarse``, ``opacity_coarse``, ``depth_coarse``.
    """
    if origins.ndim != 2 or origins.shape[-1] != 3 or dirs.shape != origins.shape:
        raise ValueError(f"origins and dirs must both be (R, 3), got {tuple(origins.shape)}, {tuple(dirs.shape)}")
    if settings.ndc:
        raise ValueError("render_rays: ndc=True needs the camera (render_image), or rays mapped by ndc_rays first")
    near, far, n_samples, split_colour = settings.near, settings.far, settings.n_samples, settings.split_colour
    if view_dirs is None:
        view_dirs = dirs / torch.linalg.norm(dirs, dim=-1, keepdim=True)
    if settings.contraction_box is None:
        bins = dict(near=near, far=far, n_samples=n_samples, aabb=settings.aabb, perturb=perturb, generator=generator)
        fast = fused_bins(origins, dirs, **bins)
        t, hit = fast if fast is not None else stratified_bins(origins, dirs, **bins)
    else:
        t, hit = contracted_bins(origins, dirs, near=near, far=far, n_samples=n_samples, box=settings.contraction_box,
                                 perturb=perturb, generator=generator)

    @no_type_check  # a closure made per call: the test suite's type-check hook would wrap it anew each time (~1 ms)
    def evaluate(fn: FieldFn, t: Tensor) -> tuple[dict[str, Tensor], int, int]:
        if split_colour and not splits_colour(fn):
            raise ValueError("render_rays: split_colour=True needs a field with feature(x) and rgb(x, d, feat) methods")
        # The C++ path where it applies; it gives no gradient through the weights, which return_samples' users
        # (the distortion and keypoint-depth losses) need.
        fused = not return_samples and fused_render_applies(origins, t, settings.occupancy, settings.background)
        if split_colour or (split_colour is None and splits_colour(fn)):
            if fused:
                return evaluate_split_fused(fn, origins, dirs, view_dirs, t, settings, generator)
            sig, col, n, n_col = _evaluate_split(fn, origins, dirs, view_dirs, t, settings, generator)
        else:
            sig, col, n = _evaluate(fn, origins, dirs, view_dirs, t, settings, generator)
            n_col = n
            if fused:  # the same compositing as the two-pass path's, so both give the same bits
                return composite_dense(t, sig, col, settings.background, dense_weights=settings.n_importance > 0), n, n
        return composite(sig, col, t, background=settings.background), n, n_col

    out, n_evals, n_col = evaluate(field_fn, t)
    result = {"rgb": out["rgb"], "depth": out["depth"], "opacity": out["opacity"], "hit": hit}
    result["n_evals"] = torch.tensor(n_evals)
    result["n_evals_colour"] = torch.tensor(n_col)
    if settings.n_importance > 0:
        t_extra = sample_pdf(t, out["weights"].detach(), settings.n_importance, deterministic=not perturb,
                             generator=generator)
        t = merge_bins(t, t_extra)
        coarse = out
        out, n_fine, n_col_fine = evaluate(field_fn, t)
        result = {
            "rgb": out["rgb"], "depth": out["depth"], "opacity": out["opacity"], "hit": hit,
            "rgb_coarse": coarse["rgb"], "depth_coarse": coarse["depth"], "opacity_coarse": coarse["opacity"],
            "n_evals": torch.tensor(n_evals + n_fine), "n_evals_colour": torch.tensor(n_col + n_col_fine),
        }
    if return_samples:
        result["t"] = t
        result["weights"] = out["weights"]
    return result


def _box_pixels(box: Sequence[int], K: Intrinsics) -> tuple[Tensor, tuple[int, int]]:
    u0, v0, u1, v1 = (int(b) for b in box)
    u0, v0 = max(u0, 0), max(v0, 0)
    u1, v1 = min(u1, K.width), min(v1, K.height)
    if u1 <= u0 or v1 <= v0:
        raise ValueError(f"box {tuple(box)} (u0, v0, u1, v1) is empty inside a {K.width}x{K.height} image")
    vv, uu = torch.meshgrid(torch.arange(v0, v1), torch.arange(u0, u1), indexing="ij")
    return torch.stack([uu, vv], dim=-1).reshape(-1, 2), (v1 - v0, u1 - u0)


def render_image(
    field_fn: FieldFn,
    K: Intrinsics,
    c2w: Float[Tensor, "4 4"],
    settings: RenderSettings,
    *,
    pixels: Tensor | None = None,
    box: Sequence[int] | None = None,
    chunk: int = 2**14,
    supersample: int = 1,
) -> dict[str, Tensor]:
    """Render a whole image, a box ``(u0, v0, u1, v1)`` (half-open pixel indices), or a pixel subset.

    ``pixels`` are integer pixel indices (P, 2) as (u, v) columns/rows; the ray goes through the pixel centre.
    ``supersample=S`` > 1 renders S x S rays per pixel on a stratified grid (offsets ``(k + 0.5) / S``) and
    averages every map: the field's box-filtered area integral over the pixel, for a view whose pixels are
    coarser than the field's (the cross-check's frames). A field trained on area-integrated views (anti-aliased
    renders, or training with ``pixel_jitter``) already holds the pixel integral at each centre: filtering
    it again blurs (default scene: 27.1 dB at 1 ray, 26.3 at 4 x 4). Colour is averaged as composited (in the
    images' sRGB values, as backgrounds are composited).
    ``settings`` as :class:`RenderSettings` says (its ``background`` may be a full (H, W, 3) image, ``ndc`` maps
    the rays to NDC).

    Returns maps shaped (H, W, ...) for a full image, (h, w, ...) for a box (plus ``box``), (P, ...) for
    pixels: ``rgb``, ``opacity``, ``depth`` (distance along the ray), ``zdepth`` (camera z-depth) and the
    coarse maps when ``n_importance > 0``. Rays are rendered in chunks of ``chunk``: under ``torch.no_grad``
    memory is bounded by the chunk size at any resolution.
    """
    if c2w.shape != (4, 4):
        raise ValueError(f"c2w must be a (4, 4) camera-to-world pose, got {tuple(c2w.shape)}")
    if pixels is not None and box is not None:
        raise ValueError("give either pixels or box to render_image, not both")
    if box is not None:
        pix, shape = _box_pixels(box, K)
    elif pixels is not None:
        pix, shape = torch.as_tensor(pixels).long().reshape(-1, 2), None
        if pix.numel() and ((pix[:, 0] < 0) | (pix[:, 0] >= K.width) | (pix[:, 1] < 0) | (pix[:, 1] >= K.height)).any():
            raise ValueError(f"pixels must lie inside the {K.width}x{K.height} image")
    else:
        pix, shape = None, (K.height, K.width)
    supersample = int(supersample)
    if supersample < 1:
        raise ValueError(f"supersample={supersample} must be an integer >= 1 (rays per pixel along each axis)")
    if supersample == 1:
        if pix is None:
            o, d = pixel_rays(K, c2w)
            o, d = o.reshape(-1, 3), d.reshape(-1, 3)
        else:
            o, d = pixel_rays(K, c2w, pixels=pix.to(c2w.dtype) + 0.5)
        res = _render_flat(field_fn, K, c2w, o, d, pix, settings, chunk)
    else:
        if pix is None:
            grid = pixel_grid(K, dtype=c2w.dtype, device=c2w.device).reshape(-1, 2) - 0.5
        else:
            grid = pix.to(c2w.dtype)
        acc: dict[str, Tensor] = {}
        for k in range(supersample * supersample):
            off = torch.tensor([(k % supersample + 0.5) / supersample, (k // supersample + 0.5) / supersample],
                               dtype=c2w.dtype)
            o, d = pixel_rays(K, c2w, pixels=grid + off.to(grid.device))
            for key, v in _render_flat(field_fn, K, c2w, o, d, pix, settings, chunk).items():
                v = v.float() if v.dtype == torch.bool else v
                acc[key] = acc[key] + v if key in acc else v
        n = float(supersample * supersample)
        res = {key: (v if key.startswith("n_evals") else v / n) for key, v in acc.items()}
        res["hit"] = res["hit"] > 0
    if shape is not None:
        res = {key: (v if key.startswith("n_evals") else v.reshape(*shape, *v.shape[1:])) for key, v in res.items()}
    if box is not None:
        res["box"] = torch.tensor([int(b) for b in box])
    return res


def _render_flat(
    field_fn: FieldFn, K: Intrinsics, c2w: Tensor, o: Tensor, d: Tensor, pix: Tensor | None, settings: RenderSettings,
    chunk: int,
) -> dict[str, Tensor]:
    """Flat (P, ...) maps of the rays ``(o, d)`` through pixels ``pix`` (None: every pixel, row-major), rendered
    ``chunk`` rays at a time."""
    bg, background = None, settings.background
    if background is not None:
        background = torch.as_tensor(background)
        if background.shape == (3,):
            bg = background.to(o)
        elif background.shape == (K.height, K.width, 3):
            flat = background.to(o).reshape(-1, 3)
            bg = flat if pix is None else flat[pix[:, 1].to(flat.device) * K.width + pix[:, 0].to(flat.device)]
        else:
            raise ValueError(
                f"background must be (3,) or the image's (H, W, 3) = {(K.height, K.width, 3)}, got {tuple(background.shape)}"
            )
    view_dirs, ray_d = None, d
    rs = replace(settings, background=bg, ndc=False)
    if settings.ndc:
        view_dirs = d
        o, ray_d = ndc_rays(K, o, d, near=settings.near)
        rs = replace(rs, near=0.0, far=1.0, aabb=None)
    R, outs = o.shape[0], []
    per_ray = dict(near=rs.near, far=rs.far, background=rs.background, view_dirs=view_dirs)
    split = {k: v for k, v in per_ray.items() if isinstance(v, Tensor) and v.ndim >= 1 and v.shape[0] == R}
    for s0 in range(0, max(R, 1), chunk):
        per = {k: v[s0 : s0 + chunk] for k, v in split.items()}
        vd = per.pop("view_dirs", view_dirs)
        outs.append(render_rays(o[s0 : s0 + chunk], ray_d[s0 : s0 + chunk], field_fn, replace(rs, **per),
                                view_dirs=vd))
    out = outs[0] if len(outs) == 1 else {
        k: (sum(x[k] for x in outs) if k.startswith("n_evals") else torch.cat([x[k] for x in outs], dim=0))
        for k in outs[0]}
    # z-depth: ray distance times the cosine between the unit ray and the camera's viewing axis (-z).
    if not settings.ndc:
        cos = -(d @ c2w[:3, 2].to(d))
        out["zdepth"] = out["depth"] * cos
    return out
