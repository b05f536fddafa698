"""Where along each ray the field is evaluated: AABB clipping, stratified bins, importance resampling.

All functions here are ``@torch.no_grad()``: sample positions are not differentiated (gradients reach the field
through the densities and colours at those positions, and the ray origins/directions through ``o + t d``,
which :mod:`codesign.render.renderer` forms outside these functions).

Samples are described by bin edges ``t`` (R, S+1) along unit-direction rays; sample ``i`` sits at the bin's
midpoint (which is also a jittered stratified position when ``perturb=True``). A ray that misses the box gets
degenerate bins (all edges equal), so every interval has zero length, zero weight, and the ray shows the
background.

Example:
    >>> o = torch.tensor([[0.0, 0.0, 3.0]]); d = torch.tensor([[0.0, 0.0, -1.0]])
    >>> aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    >>> t, hit = stratified_bins(o, d, near=0.0, far=10.0, n_samples=4, aabb=aabb)
    >>> t[0].tolist(), hit.tolist()
    ([2.0, 2.5, 3.0, 3.5, 4.0], [True])
"""

from __future__ import annotations

import torch
from jaxtyping import Bool, Float
from torch import Tensor

from codesign.geometry.rays import ray_aabb

__all__ = ["stratified_bins", "sample_pdf", "merge_bins", "bin_midpoints"]


def _as_ray_tensor(v: float | Tensor, R: int, like: Tensor) -> Tensor:
    v = torch.as_tensor(v, dtype=like.dtype, device=like.device)
    return v.expand(R) if v.ndim == 0 else v.reshape(R)


@torch.no_grad()
def stratified_bins(
    origins: Float[Tensor, "R 3"],
    dirs: Float[Tensor, "R 3"],
    *,
    near: float | Float[Tensor, "R"],
    far: float | Float[Tensor, "R"],
    n_samples: int,
    aabb: Float[Tensor, "2 3"] | None = None,
    perturb: bool = False,
    generator: torch.Generator | None = None,
) -> tuple[Float[Tensor, "R {n_samples}+1"], Bool[Tensor, "R"]]:
    """Stratified bins on ``[near, far]`` clipped to the AABB; returns bin edges (R, S+1) and hit mask (R,).

    ``near``/``far`` are scalars or per-ray tensors. With ``perturb`` each sample is drawn uniformly inside its
    stratum and the bins become the midpoints between consecutive samples (first/last edges stay at the segment
    ends): the bins still tile the segment, now with random widths, and the renderer evaluates bin centres.
    Rays that miss the box (or whose segment is empty) get all edges at the segment start.
    """
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    R = origins.shape[0]
    lo = _as_ray_tensor(near, R, origins)
    hi = _as_ray_tensor(far, R, origins)
    if aabb is not None:
        t_in, t_out, box_hit = ray_aabb(origins, dirs, aabb)
        lo = torch.maximum(lo, t_in)
        hi = torch.where(box_hit, torch.minimum(hi, t_out), lo)
    hit = hi > lo
    hi = torch.where(hit, hi, lo)
    u = torch.linspace(0.0, 1.0, n_samples + 1, dtype=origins.dtype, device=origins.device).expand(R, -1)
    if perturb:
        jitter = torch.rand((R, n_samples), generator=generator, dtype=origins.dtype, device=origins.device)
        pts = (torch.arange(n_samples, dtype=origins.dtype, device=origins.device) + jitter) / n_samples
        mids = 0.5 * (pts[:, 1:] + pts[:, :-1])
        u = torch.cat([torch.zeros_like(pts[:, :1]), mids, torch.ones_like(pts[:, :1])], dim=-1)
    t = lo[:, None] + (hi - lo)[:, None] * u
    return t, hit


def bin_midpoints(t: Float[Tensor, "R E"]) -> Float[Tensor, "R E-1"]:
    """Centres of the bins."""
    return 0.5 * (t[..., 1:] + t[..., :-1])


@torch.no_grad()
def sample_pdf(
    bins: Float[Tensor, "R E"],
    weights: Float[Tensor, "R E-1"],
    n_samples: int,
    *,
    deterministic: bool = False,
    generator: torch.Generator | None = None,
) -> Float[Tensor, "R {n_samples}"]:
    """Draw ``n_samples`` distances per ray from the piecewise-constant pdf given by ``weights`` over ``bins``.

    Inverse-CDF sampling. A ray whose weights are all zero (empty space, missed box) samples its bins
    uniformly instead of dividing by zero, so the output is always finite and inside ``[bins[0], bins[-1]]``.
    Returned distances are sorted per ray. No gradient flows to ``bins`` or ``weights``.
    """
    R, S = weights.shape
    if bins.shape != (R, S + 1):
        raise ValueError(f"bins must be (R, S+1) = {(R, S + 1)} for weights {(R, S)}, got {tuple(bins.shape)}")
    w = weights.clamp_min(0.0)
    total = w.sum(dim=-1, keepdim=True)
    empty = total <= 0
    # Rays without weight fall back to a uniform pdf; the others are normalised by a positive total.
    pdf = torch.where(empty, torch.full_like(w, 1.0 / S), w / torch.where(empty, torch.ones_like(total), total))
    cdf = torch.cumsum(pdf, dim=-1)
    cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf[:, :-1].clamp(max=1.0), torch.ones_like(cdf[:, :1])], dim=-1)
    if deterministic:
        u = torch.linspace(0.0, 1.0, n_samples + 2, dtype=w.dtype, device=w.device)[1:-1].expand(R, -1)
    else:
        u = torch.rand((R, n_samples), generator=generator, dtype=w.dtype, device=w.device)
    u = u.contiguous()
    idx = torch.searchsorted(cdf, u, right=True)
    below = (idx - 1).clamp(0, S)
    above = idx.clamp(0, S)
    c0, c1 = torch.gather(cdf, 1, below), torch.gather(cdf, 1, above)
    b0, b1 = torch.gather(bins, 1, below), torch.gather(bins, 1, above)
    denom = c1 - c0
    # A zero-probability bin (denom 0) can only be hit at its edge; put the sample there instead of 0/0.
    frac = torch.where(denom > 0, (u - c0) / torch.where(denom > 0, denom, torch.ones_like(denom)), torch.zeros_like(u))
    samples = b0 + frac.clamp(0.0, 1.0) * (b1 - b0)
    return torch.sort(samples, dim=-1).values


@torch.no_grad()
def merge_bins(bins: Float[Tensor, "R E"], extra: Float[Tensor, "R N"]) -> Float[Tensor, "R E+N"]:
    """Bins around the union of the coarse sample centres and ``extra`` distances (NeRF's fine pass).

    The merged samples are sorted; the new edges are the midpoints between consecutive samples, with the
    coarse segment's ends kept as first and last edge, so the fine bins tile the same segment.
    """
    pts = torch.sort(torch.cat([bin_midpoints(bins), extra], dim=-1), dim=-1).values
    mids = 0.5 * (pts[:, 1:] + pts[:, :-1])
    return torch.cat([bins[:, :1], mids, bins[:, -1:]], dim=-1)
