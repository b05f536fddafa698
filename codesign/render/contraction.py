"""Scene contraction of unbounded space (mip-NeRF 360, nerfacto) and the samples that go with it.

A capture without object masks shows the whole scene: every ray ends on something (a wall, the table, the
floor), far beyond the object. Its field lives in *contracted* space. Points are first normalised by the
contraction box (centre ``c``, half-sides ``h``: ``u = (x - c) / h``, so the box is the unit ball ``|u| <= 1``),
then

    contract(u) = u                              if |u| <= 1
                  (2 - 1 / |u|) u / |u|          otherwise,

which maps all of space into ``|y| < 2`` and the box onto itself, unchanged.

**Norm: L-inf** (``|u| = max_i |u_i|``), as nerfacto, not mip-NeRF 360's L2: the unit L-inf ball *is* the
box, so the box keeps its full resolution and nothing outside it is pulled in, and the contracted space is
the cube ``[-2, 2]^3`` that an axis-aligned feature grid and occupancy grid tile with no wasted corners (an L2
ball in a cube leaves 48 % of the cube's cells unused). mip-NeRF 360 chose L2 for its Gaussians' smooth
linearisation, which a grid does not need.

Samples along a ray (:func:`contracted_bins`, mip-NeRF 360's idea, nerfacto's piecewise sampler): half of
them linear in distance from ``near`` to where the ray leaves the box, the other half linear in *disparity*
(inverse distance) from there to ``far``: in contracted space the second half is roughly evenly spaced too.

The occupancy grid of a contracted field (:class:`codesign.render.occupancy.OccupancyGrid` with
``contraction``) tiles the cube; its cells far out cover huge world lengths, so a cell is judged by its
optical depth ``σ · L`` (``L``: the world length of the cell along the radius, :func:`world_length_scale`)
rather than by ``σ``.

Example:
    >>> box = torch.tensor([[-1.0, -1, -1], [1.0, 1, 1]])
    >>> contract(torch.tensor([[0.5, 0.0, 0.0], [2.0, 0.0, 0.0], [1e9, 0.0, 0.0]]), box).tolist()
    [[0.5, 0.0, 0.0], [1.5, 0.0, 0.0], [2.0, 0.0, 0.0]]
"""

from __future__ import annotations

from typing import Literal

import torch
from jaxtyping import Bool, Float
from torch import Tensor

from codesign.geometry.rays import ray_aabb

__all__ = ["CONTRACTIONS", "Contraction", "FAR_BOX_SIDES", "INNER_FRACTION", "contract", "uncontract", "world_length_scale", "contracted_bins",
           "contraction_box", "sampler_coordinate", "distortion_loss"]

Contraction = Literal["linf"]
CONTRACTIONS: tuple[str, ...] = ("linf",)
"""The scene contractions a field can be built with (the L-inf one; see the module docstring for why)."""

FAR_BOX_SIDES = 100.0
"""A whole-scene field's rays end this many sides of its contraction box away, in training
(:func:`codesign.optim.train.train_field`'s default ``far``) and rendering alike; at ``|u| = 100`` the
contracted norm is 1.99 of 2."""
INNER_FRACTION = 0.5
"""The share of :func:`contracted_bins`' samples linear in distance inside the box (the rest: in disparity)."""

_EPS = 1e-6


def _normalise(x: Tensor, box: Tensor) -> Tensor:
    lo, hi = box[0].to(x), box[1].to(x)
    return (x - 0.5 * (lo + hi)) / (0.5 * (hi - lo))


def contract(x: Float[Tensor, "N 3"], box: Float[Tensor, "2 3"]) -> Float[Tensor, "N 3"]:
    """World points (N, 3) -> contracted points in ``[-2, 2]^3`` (L-inf; the box maps to ``[-1, 1]^3``).

    Differentiable in ``x`` (the pose plug-in moves rays); far points approach the cube's surface.
    """
    u = _normalise(x, box)
    n = u.abs().amax(dim=-1, keepdim=True)
    safe = n.clamp_min(1.0)
    return torch.where(n <= 1.0, u, (2.0 - 1.0 / safe) * u / safe)


def uncontract(y: Float[Tensor, "N 3"], box: Float[Tensor, "2 3"]) -> Float[Tensor, "N 3"]:
    """The inverse of :func:`contract` for ``|y|_inf < 2`` (points on the surface are pulled just inside)."""
    lo, hi = box[0].to(y), box[1].to(y)
    n = y.abs().amax(dim=-1, keepdim=True)
    nc = n.clamp(1.0, 2.0 - _EPS)
    r = 1.0 / (2.0 - nc)  # |u| of a point whose contracted norm is nc
    u = torch.where(n <= 1.0, y, y / nc * r)
    return 0.5 * (lo + hi) + u * 0.5 * (hi - lo)


def world_length_scale(y: Float[Tensor, "N 3"]) -> Float[Tensor, "N"]:
    """How many normalised world units one contracted unit spans at ``y``, at most (along the radius).

    Inside the box 1; outside, ``d|u| / d|y| = |u|^2 = 1 / (2 - |y|)^2`` (the tangential stretch
    ``|u| / (2 - 1/|u|)`` is never larger for ``|u| >= 1``).
    """
    n = y.abs().amax(dim=-1).clamp(1.0, 2.0 - _EPS)
    return 1.0 / (2.0 - n) ** 2


def contraction_box(scene_box: Tensor, camera_centres: Tensor, pad: float = 0.05) -> Tensor:
    """The box a whole-scene capture is contracted by: the scene box and every camera centre, padded by
    ``pad`` of its largest side (mip-NeRF 360 and nerfacto scale the scene so the cameras sit inside the unit
    ball: the region the cameras move through is modelled at full resolution, what lies beyond contracted)."""
    pts = torch.cat([scene_box.reshape(2, 3).to(torch.float32), camera_centres.reshape(-1, 3).to(torch.float32)])
    lo, hi = pts.amin(dim=0), pts.amax(dim=0)
    side = float((hi - lo).max())
    return torch.stack([lo - pad * side, hi + pad * side])


@torch.no_grad()
def _segments(origins: Tensor, dirs: Tensor, near: float | Tensor, far: float | Tensor,
              box: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per ray (R,): the start, where the linear part ends (the ray leaves the box) and the end."""
    R = origins.shape[0]
    dt, dev = origins.dtype, origins.device
    lo = torch.as_tensor(near, dtype=dt, device=dev)
    lo = (lo.expand(R) if lo.ndim == 0 else lo.reshape(R)).clamp_min(1e-4 * float((box[1] - box[0]).max()))
    hi = torch.as_tensor(far, dtype=dt, device=dev)
    hi = hi.expand(R) if hi.ndim == 0 else hi.reshape(R)
    _, t_out, box_hit = ray_aabb(origins, dirs, box.to(origins))
    t_mid = torch.where(box_hit & (t_out > lo), t_out, 2.0 * lo)
    t_mid = torch.minimum(t_mid, 0.5 * (lo + hi))
    hi = torch.maximum(hi, t_mid * (1.0 + 1e-4))
    return lo, t_mid, hi


@torch.no_grad()
def sampler_coordinate(
    t: Float[Tensor, "R E"],
    origins: Float[Tensor, "R 3"],
    dirs: Float[Tensor, "R 3"],
    *,
    near: float | Float[Tensor, "R"],
    far: float | Float[Tensor, "R"],
    box: Float[Tensor, "2 3"],
) -> Float[Tensor, "R E"]:
    """Distances ``t`` along the rays as :func:`contracted_bins`' own parameter ``s`` in [0, 1] (linear in
    distance inside the box, in disparity beyond): the normalised ray coordinate of mip-NeRF 360's distortion
    loss (:func:`distortion_loss`)."""
    lo, t_mid, hi = (v[:, None] for v in _segments(origins, dirs, near, far, box))
    f = INNER_FRACTION
    tc = t.clamp_min(1e-12)
    inner = f * (t - lo) / (t_mid - lo)
    outer = f + (1.0 - f) * (1.0 / t_mid - 1.0 / tc) / (1.0 / t_mid - 1.0 / hi)
    return torch.where(t <= t_mid, inner, outer).clamp(0.0, 1.0)


def distortion_loss(s: Float[Tensor, "R E"], w: Float[Tensor, "R E-1"]) -> Float[Tensor, ""]:
    """mip-NeRF 360's distortion loss, mean over rays: ``Σ_ij w_i w_j |m_i - m_j| + 1/3 Σ_i w_i² (s_{i+1} - s_i)``
    (``m`` the bins' midpoints in the normalised coordinate ``s``), in its O(S) form. Small when each ray's
    weight sits in one compact stretch: it keeps a whole-scene field from smearing a ray's colour over many
    far slabs (a view-dependent backdrop that fits the training views and no other)."""
    m = 0.5 * (s[:, 1:] + s[:, :-1])
    delta = s[:, 1:] - s[:, :-1]
    w_before = torch.cumsum(w, dim=-1) - w
    wm_before = torch.cumsum(w * m, dim=-1) - w * m
    bi = 2.0 * (w * (m * w_before - wm_before)).sum(-1)
    uni = (w * w * delta).sum(-1) / 3.0
    return (bi + uni).mean()


@torch.no_grad()
def contracted_bins(
    origins: Float[Tensor, "R 3"],
    dirs: Float[Tensor, "R 3"],
    *,
    near: float | Float[Tensor, "R"],
    far: float | Float[Tensor, "R"],
    n_samples: int,
    box: Float[Tensor, "2 3"],
    perturb: bool = False,
    generator: torch.Generator | None = None,
) -> tuple[Float[Tensor, "R {n_samples}+1"], Bool[Tensor, "R"]]:
    """Bin edges (R, S+1) on ``[near, far]`` for an unbounded scene: :data:`INNER_FRACTION` of the bins linear in
    distance up to where the ray leaves ``box``, the rest linear in disparity ``1/t`` out to ``far``.

    ``perturb`` jitters each sample inside its stratum (as :func:`codesign.render.sampling.stratified_bins`,
    in the sampler's own parameter, so the disparity half is jittered in disparity). Every ray is kept (the
    second return value is all True): there is no box to miss. A ray that starts outside the box, or leaves
    it within ``near``, gets its linear part over ``[near, 2 near]`` (a short stretch; its samples are
    where the disparity part needs them anyway).
    """
    if n_samples < 2:
        raise ValueError(f"contracted_bins: n_samples must be >= 2, got {n_samples}")
    R = origins.shape[0]
    dt, dev = origins.dtype, origins.device
    lo, t_mid, hi = _segments(origins, dirs, near, far, box)
    u = torch.linspace(0.0, 1.0, n_samples + 1, dtype=dt, device=dev).expand(R, -1)
    if perturb:
        jitter = torch.rand((R, n_samples), generator=generator, dtype=dt, device=dev)
        pts = (torch.arange(n_samples, dtype=dt, device=dev) + jitter) / n_samples
        mids = 0.5 * (pts[:, 1:] + pts[:, :-1])
        u = torch.cat([torch.zeros_like(pts[:, :1]), mids, torch.ones_like(pts[:, :1])], dim=-1)
    f = INNER_FRACTION
    lin = lo[:, None] + (t_mid - lo)[:, None] * (u / f)
    s = ((u - f) / (1.0 - f)).clamp(0.0, 1.0)
    disp = 1.0 / ((1.0 - s) / t_mid[:, None] + s / hi[:, None])
    t = torch.where(u <= f, lin, disp)
    return t, torch.ones(R, dtype=torch.bool, device=dev)
