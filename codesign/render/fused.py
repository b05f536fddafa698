"""The renderer's two-pass training path with its bookkeeping in C++ (``csrc/render.cpp``).

:func:`codesign.render.renderer.render_rays` uses it where it applies (a field with ``feature`` and ``rgb``,
CPU float32 rays, no contraction, no differentiable ``weights`` asked for) and falls back to the pure-PyTorch
path everywhere else. What moves to C++ is what PyTorch runs as many small passes over the dense (R, S)
layout: which bins the occupancy grid keeps, the compositing weights that choose where colour is evaluated,
and compositing itself with its backward, straight from the packed samples (no dense scatter of densities
and colours, no gathers of their gradients). The field is still evaluated, and differentiated, by PyTorch on
the packed samples, so gradients reach ``origins``/``dirs`` through ``x = o + t d`` as before.

Values and gradients match the pure path to float32 rounding (the running sums are in double in both; the
sums over a ray's samples are in double here, in float there). :func:`fused_rendering` switches it off within
a block, and ``CODESIGN_RENDER_KERNEL=torch`` for a whole process, for comparisons and benchmarks.
"""

from __future__ import annotations

import contextlib
import math
import os
from typing import Iterator

import torch
from jaxtyping import Float, Int
from torch import Tensor
from torch.profiler import record_function

from codesign.render.occupancy import OccupancyGrid
from codesign.render.volrend import DEPTH_EPS, add_density_noise

__all__ = ["fused_rendering", "fused_render_applies", "fused_bins", "composite_packed", "composite_dense",
           "evaluate_split_fused"]

SEGMENT = 16
"""Samples per ray in each density segment of the two-pass path (the unit of early termination), here and in
the pure path (``renderer._evaluate_split``)."""
# CODESIGN_RENDER_KERNEL=torch starts a process with the pure-PyTorch path (A/B runs of a whole command).
_enabled = os.environ.get("CODESIGN_RENDER_KERNEL", "fused").strip().lower() != "torch"


@contextlib.contextmanager
def fused_rendering(enabled: bool) -> Iterator[None]:
    """Within the block, render with (``True``, the default where it applies) or without the C++ path."""
    global _enabled
    old, _enabled = _enabled, bool(enabled)
    try:
        yield
    finally:
        _enabled = old


def _ext():
    from codesign.extensions import load_render_ext

    return load_render_ext()


def fused_render_applies(origins: Tensor, t: Tensor, occupancy: OccupancyGrid | None, background: Tensor | None) -> bool:
    """Whether :func:`evaluate_split_fused` can render these rays (the caller checks the field and outputs)."""
    if not _enabled or origins.device.type != "cpu" or origins.dtype != torch.float32 or t.dtype != torch.float32:
        return False
    if occupancy is not None and (occupancy.contraction is not None or occupancy.binary.device.type != "cpu"):
        return False
    if background is not None and (background.device.type != "cpu" or background.shape not in ((3,), (origins.shape[0], 3))):
        return False
    return _ext() is not None


@torch.no_grad()
def fused_bins(
    origins: Float[Tensor, "R 3"],
    dirs: Float[Tensor, "R 3"],
    *,
    near: float | Float[Tensor, "R"],
    far: float | Float[Tensor, "R"],
    n_samples: int,
    aabb: Float[Tensor, "2 3"] | None = None,
    perturb: bool = False,
    generator: torch.Generator | None = None,
) -> tuple[Float[Tensor, "R {n_samples}+1"], Tensor] | None:
    """:func:`~codesign.render.sampling.stratified_bins` in one C++ pass (the same jitter drawn from ``generator``,
    the same edges), or ``None`` where it does not apply (switched off, not CPU float32, no build)."""
    if not _enabled or origins.device.type != "cpu" or origins.dtype != torch.float32 or dirs.dtype != torch.float32:
        return None
    ext = _ext()
    if ext is None or n_samples < 1:
        return None
    R = origins.shape[0]
    lo = torch.as_tensor(near, dtype=torch.float32).reshape(-1)
    hi = torch.as_tensor(far, dtype=torch.float32).reshape(-1)
    if lo.numel() not in (1, R) or hi.numel() not in (1, R):
        return None
    box = torch.empty(0) if aabb is None else aabb.to(torch.float32)
    if perturb:
        jitter, u = torch.rand((R, n_samples), generator=generator, dtype=torch.float32), torch.empty(0)
    else:
        jitter, u = torch.empty(0), torch.linspace(0.0, 1.0, n_samples + 1, dtype=torch.float32)
    t, hit = ext.stratified_bins(origins.detach(), dirs.detach(), lo, hi, box, jitter, u)
    return t, hit


class _PackedComposite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sigma_p, rgb_p, bg, t, flat, pick, dense_weights):  # type: ignore[override]
        color, depth, opacity, w, trans, em1, dense = _ext().composite_forward(t, sigma_p, flat, rgb_p, pick, bg,
                                                                               DEPTH_EPS, dense_weights)
        ctx.save_for_backward(sigma_p, rgb_p, bg, t, flat, pick, w, trans, em1, depth, opacity)
        ctx.mark_non_differentiable(w, dense)
        return color, depth, opacity, w, dense

    @staticmethod
    def backward(ctx, g_rgb, g_depth, g_opacity, _gw, _gd):  # type: ignore[override]
        sigma_p, rgb_p, bg, t, flat, pick, w, trans, em1, depth, opacity = ctx.saved_tensors
        g_sigma, g_col, g_bg = _ext().composite_backward(g_rgb, g_depth, g_opacity, t, sigma_p, flat, rgb_p, pick,
                                                         bg, w, trans, em1, depth, opacity, DEPTH_EPS)
        return g_sigma, g_col, (g_bg if ctx.needs_input_grad[2] else None), None, None, None, None


def composite_packed(
    t: Float[Tensor, "R E"],
    sigma: Float[Tensor, "N"],
    flat: Int[Tensor, "N"],
    rgb: Float[Tensor, "M 3"],
    pick: Int[Tensor, "M"],
    background: Float[Tensor, "3"] | Float[Tensor, "R 3"] | None = None,
    *,
    dense_weights: bool = False,
) -> dict[str, Tensor]:
    """:func:`~codesign.render.volrend.composite` of packed samples: densities ``sigma`` in bins ``flat``
    (``ray * S + bin``, each bin at most once), colours ``rgb`` of the samples ``pick`` (indices into ``sigma``;
    the others are black); bins without a sample are empty. Differentiable in ``sigma``, ``rgb`` and
    ``background``. Also returns the packed weights ``weights_packed`` (N) and, with ``dense_weights``, the
    (R, S) ``weights``, both without gradient."""
    bg = torch.empty(0) if background is None else background.to(torch.float32).contiguous()
    color, depth, opacity, w, dense = _PackedComposite.apply(
        sigma.contiguous(), rgb.contiguous(), bg, t.contiguous(), flat.contiguous(), pick.contiguous(),
        bool(dense_weights))
    out = {"rgb": color, "depth": depth, "opacity": opacity, "weights_packed": w}
    if dense_weights:
        out["weights"] = dense
    return out


def composite_dense(
    t: Float[Tensor, "R E"],
    sigma: Float[Tensor, "R S"],
    rgb: Float[Tensor, "R S 3"],
    background: Float[Tensor, "3"] | Float[Tensor, "R 3"] | None = None,
    *,
    dense_weights: bool = False,
) -> dict[str, Tensor]:
    """:func:`composite_packed` of every bin (the single-pass path's dense layout, zeros where nothing was
    evaluated): the same sums in the same order as the two-pass path's, so a field rendered either way gives
    the same bits wherever both evaluate the same samples (a zero perturbation renders its base exactly)."""
    every = torch.arange(sigma.numel())
    return composite_packed(t, sigma.reshape(-1), every, rgb.reshape(-1, 3), every, background,
                            dense_weights=dense_weights)


def evaluate_split_fused(
    field_fn,
    origins: Float[Tensor, "R 3"],
    dirs: Float[Tensor, "R 3"],
    view_dirs: Float[Tensor, "R 3"],
    t: Float[Tensor, "R E"],
    settings,
    generator: torch.Generator | None,
) -> tuple[dict[str, Tensor], int, int]:
    """:func:`codesign.render.renderer._evaluate_split` followed by compositing, in the packed layout
    (``field_fn`` has ``feature`` and ``rgb``; ``settings`` is the call's ``RenderSettings``).

    The same samples, segments, early termination and colour selection as the pure path; returns the
    composite (``rgb``, ``depth``, ``opacity``, and the dense ``weights`` when ``n_importance > 0``) and the
    density and colour evaluation counts.
    """
    ext = _ext()
    R, S = t.shape[0], t.shape[1] - 1
    occ = settings.occupancy
    early, colour_eps = settings.early_stop_eps, settings.colour_eps
    # Positions are formed in C++ unless a gradient must reach the rays through them (pose refinement).
    differentiable = origins.requires_grad or dirs.requires_grad
    with record_function("render.positions"), torch.no_grad():
        if occ is None:
            keep = ext.occupied_bins(origins.detach(), dirs.detach(), t, torch.empty(0, dtype=torch.bool), torch.empty(0))
        else:
            keep = ext.occupied_bins(origins.detach(), dirs.detach(), t, occ.binary, occ.aabb.to(torch.float32))
        mids = (0.5 * (t[:, 1:] + t[:, :-1])).reshape(-1) if differentiable else None
    seg = S if early <= 0 else SEGMENT
    log_stop = -math.log(early) if early > 0 else math.inf
    flats, sigs, feats, xs = [], [], [], []
    optical = torch.zeros(R, dtype=t.dtype)
    o_in, d_in = (torch.empty(0), torch.empty(0)) if differentiable else (origins, dirs)
    for s0 in range(0, S, seg):
        s1 = min(S, s0 + seg)
        rr, fl, x = ext.segment_samples(keep, optical, s0, s1, log_stop, t, o_in, d_in)
        if rr.numel() == 0:
            continue
        if differentiable:
            x = origins.index_select(0, rr) + dirs.index_select(0, rr) * mids.index_select(0, fl)[:, None]
        with record_function("render.density_pass"):
            s_val, f_val = field_fn.feature(x)
        s_val = add_density_noise(s_val.reshape(-1).to(t.dtype), settings.raw_noise_std, generator)
        flats.append(fl)
        sigs.append(s_val)
        feats.append(f_val)
        xs.append(x)
        if early > 0 and s1 < S:
            ext.add_optical_depth(optical, rr, fl, s_val.detach(), t)
    bg, dense = settings.background, settings.n_importance > 0  # the fine pass resamples by the dense weights
    if not flats:
        empty = torch.empty(0, dtype=torch.long)
        out = composite_packed(t, torch.empty(0, dtype=t.dtype), empty, torch.empty(0, 3, dtype=t.dtype), empty, bg,
                               dense_weights=dense)
        return out, 0, 0
    cat = lambda parts: parts[0] if len(parts) == 1 else torch.cat(parts)  # noqa: E731
    flat, sigma, feat, x_all = cat(flats), cat(sigs), cat(feats), cat(xs)
    with torch.no_grad():
        thr = max(colour_eps, early)
        w = ext.packed_weights(t, sigma.detach().to(torch.float32), flat)
        pick = torch.nonzero(w > thr).squeeze(-1) if thr > 0 else torch.arange(flat.numel())
    if pick.numel() > 0:
        ray = torch.div(flat.index_select(0, pick), S, rounding_mode="floor")
        with record_function("render.colour_pass"):
            rgb = field_fn.rgb(x_all.index_select(0, pick), view_dirs.index_select(0, ray), feat.index_select(0, pick))
        rgb = rgb.reshape(-1, 3).to(t.dtype)
    else:
        rgb = torch.empty(0, 3, dtype=t.dtype)
    out = composite_packed(t, sigma, flat, rgb, pick, bg, dense_weights=dense)
    return out, int(flat.numel()), int(pick.numel())
