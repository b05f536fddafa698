"""Emission-absorption compositing along rays, with transmittance in log space.

For a ray with samples ``i = 0..S-1``, densities ``σ_i >= 0`` and interval lengths ``δ_i``::

    τ_i = σ_i δ_i                          (optical depth of interval i)
    T_i = exp(-Σ_{j<i} τ_j)                (transmittance up to interval i: exclusive cumulative sum)
    w_i = T_i (1 - exp(-τ_i)) = -T_i expm1(-τ_i)
    C   = Σ w_i c_i + (1 - Σ w_i) c_bg,    D = Σ w_i t_i / max(Σ w_i, ε_D)

The sum is never formed as ``cumprod(1 - α)``: ``exp`` of a sum of non-negative terms stays in [0, 1] for any
σ (1e6 and beyond) and any δ (1e-6 and below), ``expm1`` keeps ``1 - exp(-τ)`` accurate when τ is tiny, and
the weights telescope, ``Σ w_i = 1 - exp(-Σ τ_i) <= 1``, so opacity is in [0, 1] exactly as maths says.

Everything here is differentiable with respect to ``sigma`` and ``rgb`` (and ``t``); nothing is sampled.

Density noise (seed 002's ``raw_noise_std``) is added *before* the density activation in the original NeRF. The
field contract returns activated densities, so :func:`add_density_noise` applies the noise to the activated
value, ``relu(σ + n)``: for a ReLU field this equals ``relu(raw + n)`` wherever ``raw >= 0`` (where the ray
sees matter) and only differs in empty space, where both are mostly zero. :func:`codesign.render.renderer.render_rays`
calls it when ``raw_noise_std > 0``; :func:`composite` itself is deterministic.

Example:
    >>> sigma = torch.full((2, 4), 10.0); rgb = torch.ones(2, 4, 3)
    >>> t = torch.linspace(0, 1, 5).expand(2, 5)
    >>> out = composite(sigma, rgb, t, background=torch.zeros(3))
    >>> bool((out["opacity"] <= 1).all())
    True
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

__all__ = ["composite", "render_weights", "add_density_noise", "DEPTH_EPS"]

# Expected depth divides by opacity; rays with opacity below this carry no surface (their depth is ~0 anyway)
# and the floor keeps the gradient of the division bounded (at most 1 / DEPTH_EPS per unit weight).
DEPTH_EPS = 1e-6


def render_weights(
    sigma: Float[Tensor, "R S"], deltas: Float[Tensor, "R S"]
) -> tuple[Float[Tensor, "R S"], Float[Tensor, "R S"]]:
    """Compositing weights and transmittance ``(w, T)`` from densities and interval lengths (log space)."""
    tau = sigma * deltas
    # Exclusive cumulative sum: shift the inclusive one right by one interval.
    cum = torch.cumsum(tau, dim=-1)
    excl = torch.cat([torch.zeros_like(cum[..., :1]), cum[..., :-1]], dim=-1)
    trans = torch.exp(-excl)
    weights = -trans * torch.expm1(-tau)
    return weights, trans


def composite(
    sigma: Float[Tensor, "R S"],
    rgb: Float[Tensor, "R S 3"],
    t: Float[Tensor, "R S+1"] | Float[Tensor, "R S"],
    *,
    background: Float[Tensor, "3"] | Float[Tensor, "R 3"] | None = None,
    midpoints: Float[Tensor, "R S"] | None = None,
) -> dict[str, Tensor]:
    """Composite samples along rays.

    Args:
        sigma: (R, S) densities, >= 0.
        rgb: (R, S, 3) colours in [0, 1].
        t: either (R, S+1) bin edges along the ray (sample i lies in ``[t_i, t_{i+1}]``) or (R, S) interval
            lengths ``δ``; with lengths, depth uses ``midpoints`` if given, else ``cumsum(δ) - δ/2`` (distance
            from the first edge).
        background: colour (3,) or per-ray colours (R, 3) seen through the remaining transmittance; ``None``
            composites over black (premultiplied colour).
        midpoints: optional (R, S) sample distances for depth when ``t`` holds interval lengths.

    Returns:
        dict with ``rgb`` (R, 3), ``depth`` (R,) expected ray distance of the surface (normalised by opacity),
        ``opacity`` (R,) = Σw in [0, 1], ``weights`` (R, S), ``transmittance`` (R, S).
    """
    if sigma.ndim != 2:
        raise ValueError(f"sigma must be (R, S), got shape {tuple(sigma.shape)}")
    R, S = sigma.shape
    if rgb.shape != (R, S, 3):
        raise ValueError(f"rgb must be (R, S, 3) = {(R, S, 3)} to match sigma, got {tuple(rgb.shape)}")
    if t.shape == (R, S + 1):
        deltas = t[..., 1:] - t[..., :-1]
        mids = 0.5 * (t[..., 1:] + t[..., :-1])
    elif t.shape == (R, S):
        deltas = t
        mids = midpoints if midpoints is not None else torch.cumsum(t, dim=-1) - 0.5 * t
    else:
        raise ValueError(f"t must be bin edges (R, S+1) = {(R, S + 1)} or lengths (R, S), got {tuple(t.shape)}")
    weights, trans = render_weights(sigma, deltas)
    opacity = weights.sum(dim=-1)
    color = (weights.unsqueeze(-1) * rgb).sum(dim=-2)
    if background is not None:
        bg = background.to(color)
        if bg.shape not in ((3,), (R, 3)):
            raise ValueError(f"background must be a colour (3,) or per-ray colours (R, 3), got {tuple(bg.shape)}")
        color = color + (1.0 - opacity).unsqueeze(-1) * bg
    depth = (weights * mids).sum(dim=-1) / opacity.clamp_min(DEPTH_EPS)
    return {"rgb": color, "depth": depth, "opacity": opacity, "weights": weights, "transmittance": trans}


def add_density_noise(
    sigma: Float[Tensor, "..."], std: float, generator: torch.Generator | None = None
) -> Float[Tensor, "..."]:
    """``relu(σ + std·N(0, 1))``: NeRF's density regulariser applied to activated densities (see module doc)."""
    if std <= 0.0:
        return sigma
    noise = torch.randn(sigma.shape, generator=generator, dtype=sigma.dtype, device=sigma.device) * std
    return torch.relu(sigma + noise)
