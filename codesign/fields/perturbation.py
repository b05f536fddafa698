"""The perturbation field: a zero-initialised, view-independent change Δ on top of a frozen base field.

``PerturbationField(x) -> (Δσ (N,), Δrgb (N, 3))`` is a small multi-resolution dense grid (trilinear, levels at
``base_resolution · 2^k``) decoded either by a tiny MLP whose last layer is zero (``decoder="mlp"``) or read
directly as summed Δ grids that start at zero (``decoder="linear"``). Either way the output is *exactly* zero at
initialisation and the colour Δ does not depend on the view direction, so it can be baked into a UV texture.
Coarse-to-fine: :meth:`PerturbationField.set_progress` opens finer levels with BARF's cosine window.
Outside ``region`` (a box (2, 3) or a callable ``x -> (N,)`` weight in [0, 1]) and outside the AABB, Δ is
forced to zero. The grid and its decoder are a :class:`PerturbationGrid`, the coarse-to-fine schedule a
:class:`PerturbationSchedule` (frozen settings, validated when made).

``PerturbedField(base, perturbation)`` has the base field's contract ``(x, d) -> (σ, rgb)``:

* ``rgb = apply_delta(rgb_base, Δrgb)`` with ``apply_delta(c, Δ) = c + tanh(Δ) · s`` where ``s = 1 - c`` when
  the step brightens and ``s = c`` when it darkens. The result stays in [0, 1] for any Δ (Δ = ±inf reaches 1 / 0),
  and ``c + 0`` is bit-identical to ``c`` at Δ = 0. At Δ = 0 exactly the slope is taken from the side with the
  larger room, ``max(c, 1 - c) >= 1/2``, so no colour (black or white included) has a dead gradient at init.
* ``σ = σ_base`` (colour mode) or ``σ_base · exp(log_gain · tanh(Δσ))`` (density modes): a bounded rescale of
  the existing density in ``[σ/g, σ·g]``; it never creates matter in empty space (no floaters) and is
  bit-identical at Δσ = 0.

Example:
    >>> aabb = torch.tensor([[-1.0, -1, -1], [1, 1, 1]])
    >>> p = PerturbationField(aabb)
    >>> ds, drgb = p(torch.rand(5, 3))
    >>> bool((drgb == 0).all()), tuple(drgb.shape)
    (True, (5, 3))
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn
from typing_extensions import assert_never

__all__ = [
    "PerturbationField",
    "PerturbationGrid",
    "PerturbationSchedule",
    "PerturbedField",
    "apply_delta",
    "apply_density_delta",
    "region_weight",
    "squash_linf",
]

Mode = Literal["colour", "density", "both"]
Decoder = Literal["mlp", "linear"]
Region = Tensor | Callable[[Tensor], Tensor] | None


def apply_delta(rgb: Float[Tensor, "... 3"], delta: Float[Tensor, "... 3"]) -> Float[Tensor, "... 3"]:
    """Bounded colour change ``rgb + tanh(Δ)·(1 - rgb if brightening else rgb)``, in [0, 1] for any Δ.

    Bit-identical to ``rgb`` where Δ = 0. At Δ = 0 the slope is ``max(rgb, 1 - rgb)`` (the side with room),
    so gradients are never dead at initialisation; NaN in Δ propagates (callers guard upstream).
    """
    t = torch.tanh(delta)
    # At Δ = 0 pick the branch with more room so the slope is >= 1/2 for every colour.
    up = (delta > 0) | ((delta == 0) & (rgb < 0.5))
    scale = torch.where(up, 1.0 - rgb, rgb)
    out = rgb + t * scale
    # tanh saturates to exactly ±1 for huge Δ, and rounding of rgb + (1 - rgb) can leave [0, 1] by an ulp:
    # clip the value only, keeping the slope (a plain clamp zeroes the gradient at 0 and 1, i.e. at black/white).
    return out - (out - out.clamp(0.0, 1.0)).detach()


def apply_density_delta(sigma: Float[Tensor, "..."], dsigma: Float[Tensor, "..."], log_gain: float) -> Tensor:
    """``σ · exp(log_gain · tanh(Δσ))``: bounded rescale in ``[σ e^-g, σ e^g]``, exact identity at Δσ = 0."""
    return sigma * torch.exp(log_gain * torch.tanh(dsigma))


def squash_linf(delta: Float[Tensor, "... 3"], max_change: float) -> Float[Tensor, "... 3"]:
    """``a · tanh(Δ / a)`` with ``a = atanh(max_change)``: then ``|apply_delta(c, Δ) - c| <= max_change``.

    ``apply_delta`` moves a colour by ``|tanh(Δ)| · s <= |tanh(Δ)|`` and ``|tanh(a tanh(Δ/a))| < tanh(a)``, so
    every sample's change, and hence every composited pixel's (a convex combination), stays within the bound.
    Exactly 0 at Δ = 0 and slope 1 there. ``max_change`` in (0, 1).
    """
    if not 0.0 < max_change < 1.0:
        raise ValueError(f"max_change must be in (0, 1) (an sRGB L-inf bound), got {max_change}")
    a = math.atanh(max_change)
    return a * torch.tanh(delta / a)


def region_weight(region: Region, x: Float[Tensor, "N 3"]) -> Float[Tensor, "N"] | None:
    """Weight in [0, 1] of each point for ``region`` (box (2, 3): 1 inside, 0 outside; callable: its value)."""
    if region is None:
        return None
    if callable(region) and not isinstance(region, Tensor):
        w = region(x)
        if w.shape != x.shape[:1]:
            raise ValueError(f"region callable must return one weight per point (N,), got {tuple(w.shape)}")
        return w.to(x.dtype)
    box = torch.as_tensor(region, dtype=x.dtype, device=x.device)
    if box.shape != (2, 3):
        raise ValueError(f"region box must be (2, 3) [min, max], got shape {tuple(box.shape)}")
    return ((x >= box[0]) & (x <= box[1])).all(dim=-1).to(x.dtype)


@dataclass(frozen=True)
class PerturbationGrid:
    """The multi-resolution dense grid of a :class:`PerturbationField` and how it is decoded."""

    base_resolution: int = 8
    """Vertices per axis of the coarsest level (>= 2)."""
    levels: int = 3
    """Number of levels (>= 1); level k has ``base_resolution · growth^k`` vertices per axis."""
    growth: float = 2.0
    """Resolution factor between levels."""
    features: int = 4
    """Channels per level (``decoder="mlp"``; ``"linear"`` uses the output channels)."""
    hidden: int = 32
    """Width of the MLP's hidden layer (``decoder="mlp"``)."""
    decoder: Decoder = "mlp"
    """``"mlp"`` (feature grids + MLP, last layer zero) or ``"linear"`` (summed Δ grids, all zero)."""
    init_scale: float = 0.1
    """Half-width of the uniform init of feature grids (``"mlp"`` only)."""

    def __post_init__(self) -> None:
        if self.levels < 1 or self.base_resolution < 2:
            raise ValueError(f"need levels >= 1 and base_resolution >= 2, got {self.levels}, {self.base_resolution}")
        if self.decoder not in ("mlp", "linear"):
            raise ValueError(f"decoder must be 'mlp' or 'linear', got {self.decoder!r}")
        if self.growth <= 0 or self.features < 1 or self.hidden < 1:
            raise ValueError(f"need growth > 0, features >= 1 and hidden >= 1, got {self.growth}, {self.features}, "
                             f"{self.hidden}")


@dataclass(frozen=True)
class PerturbationSchedule:
    """The coarse-to-fine schedule of a :class:`PerturbationField` (off by default: every level open)."""

    coarse_to_fine: bool = False
    """If True, levels above 0 start closed; :meth:`PerturbationField.set_progress` opens them."""
    c2f_end: float = 0.5
    """Run progress (0, 1] at which the coarse-to-fine window has opened every level."""

    def __post_init__(self) -> None:
        if not 0.0 < self.c2f_end <= 1.0:
            raise ValueError(f"c2f_end must be in (0, 1], got {self.c2f_end}")


class PerturbationField(nn.Module):
    """Zero-initialised view-independent Δ field on a multi-resolution dense grid.

    Args:
        aabb: (2, 3) box of the object; the grids span it, Δ is zero outside.
        mode: which outputs may change: ``"colour"`` (Δrgb), ``"density"`` (Δσ) or ``"both"``.
        region: optional box (2, 3) or callable ``x (N, 3) -> (N,)`` weight; Δ is multiplied by it (0 outside).
        grid: the grids and their decoder (:class:`PerturbationGrid`: 3 levels from 8 vertices per axis, doubling,
            4 features each, decoded by a 32-wide MLP).
        schedule: the coarse-to-fine window (:class:`PerturbationSchedule`: off).
        seed: seed for the feature-grid init (deterministic fields for a config seed).
        max_change: optional L-inf bound on the effective sRGB change per sample (and so per pixel), enforced
            by :func:`squash_linf` on Δrgb (a smooth reparametrisation, no projection step needed).
    """

    def __init__(
        self,
        aabb: Float[Tensor, "2 3"],
        *,
        mode: Mode = "colour",
        region: Region = None,
        grid: PerturbationGrid = PerturbationGrid(),
        schedule: PerturbationSchedule = PerturbationSchedule(),
        seed: int = 0,
        max_change: float | None = None,
    ) -> None:
        super().__init__()
        aabb = torch.as_tensor(aabb, dtype=torch.float32)
        if aabb.shape != (2, 3) or not bool((aabb[1] > aabb[0]).all()):
            raise ValueError(f"aabb must be (2, 3) [min, max] with max > min, got {aabb.tolist()}")
        if not isinstance(grid, PerturbationGrid) or not isinstance(schedule, PerturbationSchedule):
            raise TypeError(f"grid must be a PerturbationGrid and schedule a PerturbationSchedule, got "
                            f"{type(grid).__name__}, {type(schedule).__name__}")
        if mode not in ("colour", "density", "both"):
            raise ValueError(f"mode must be 'colour', 'density' or 'both', got {mode!r}")
        self.register_buffer("aabb", aabb)
        self.mode: Mode = mode
        self.region = region
        if max_change is not None:
            squash_linf(torch.zeros(1, 3), max_change)  # validates the bound
        self.max_change = max_change
        decoder, levels, features, init_scale = grid.decoder, grid.levels, grid.features, grid.init_scale
        self.decoder: Decoder = decoder
        self.levels = levels
        self.resolutions = [int(round(grid.base_resolution * grid.growth**k)) for k in range(levels)]
        n_out = 4  # Δσ, Δr, Δg, Δb
        gen = torch.Generator().manual_seed(seed)
        grids = []
        match decoder:
            case "mlp":
                for r in self.resolutions:
                    g = (torch.rand(1, features, r, r, r, generator=gen) * 2.0 - 1.0) * init_scale
                    grids.append(nn.Parameter(g))
                self.mlp = nn.Sequential(nn.Linear(3 + features * levels, grid.hidden), nn.ReLU(),
                                         nn.Linear(grid.hidden, n_out))
                # Hidden layer: PyTorch's default U(±1/sqrt(fan_in)), drawn from the seeded generator.
                first = self.mlp[0]
                bound = 1.0 / math.sqrt(first.in_features)
                with torch.no_grad():
                    first.weight.copy_((torch.rand(first.weight.shape, generator=gen) * 2 - 1) * bound)
                    first.bias.copy_((torch.rand(first.bias.shape, generator=gen) * 2 - 1) * bound)
                nn.init.zeros_(self.mlp[-1].weight)
                nn.init.zeros_(self.mlp[-1].bias)
            case "linear":
                for r in self.resolutions:
                    grids.append(nn.Parameter(torch.zeros(1, n_out, r, r, r)))
                self.mlp = None
            case _:
                assert_never(decoder)
        self.grids = nn.ParameterList(grids)
        self.c2f_end = float(schedule.c2f_end)
        self.register_buffer("window", torch.ones(levels))
        self.coarse_to_fine = bool(schedule.coarse_to_fine)
        if self.coarse_to_fine:
            self.set_progress(0.0)

    def set_progress(self, progress: float) -> None:
        """Coarse-to-fine progress of the run in [0, 1] (the package's ``set_progress`` convention).

        With ``alpha = (levels - 1) · min(progress / c2f_end, 1)`` level k has weight
        ``(1 - cos(π·clip(alpha - k + 1, 0, 1))) / 2`` (BARF's window, one level per unit of alpha): at 0 only
        level 0 is open, from ``progress = c2f_end`` on every level is. A field built without coarse-to-fine
        (:class:`PerturbationSchedule`'s default) ignores this call (all levels stay open), so schedule callbacks
        may always call it.
        """
        if not self.coarse_to_fine:
            return
        p = min(max(float(progress), 0.0), 1.0)
        alpha = (self.levels - 1) * min(p / self.c2f_end, 1.0)
        k = torch.arange(self.levels, dtype=torch.float64)
        x = (alpha - k + 1.0).clamp(0.0, 1.0)
        w = 0.5 * (1.0 - torch.cos(math.pi * x))
        w[0] = 1.0
        self.window.copy_(w.to(self.window))

    def _normalise(self, x: Tensor) -> Tensor:
        lo, hi = self.aabb[0].to(x), self.aabb[1].to(x)
        return (x - lo) / (hi - lo) * 2.0 - 1.0

    def _sample_levels(self, xn: Tensor) -> list[Tensor]:
        """Trilinear lookups of every level at normalised points (N, 3) -> list of (N, C)."""
        g = xn.reshape(1, 1, 1, -1, 3)  # grid_sample's (x, y, z) index (W, H, D)
        out = []
        for k, grid in enumerate(self.grids):
            v = F.grid_sample(grid.to(xn.dtype), g, mode="bilinear", padding_mode="border", align_corners=True)
            out.append(v.reshape(grid.shape[1], -1).t() * self.window[k].to(xn.dtype))
        return out

    def raw(self, x: Float[Tensor, "N 3"]) -> Float[Tensor, "N 4"]:
        """Unmasked decoder output (Δσ, Δrgb) at points (N, 3)."""
        xn = self._normalise(x)
        feats = self._sample_levels(xn)
        match self.decoder:
            case "mlp":
                return self.mlp(torch.cat([xn] + feats, dim=-1).to(self.mlp[0].weight.dtype)).to(x.dtype)
            case "linear":
                return torch.stack(feats, dim=0).sum(dim=0)
            case _:
                assert_never(self.decoder)

    def forward(
        self, x: Float[Tensor, "N 3"], d: Float[Tensor, "N 3"] | None = None
    ) -> tuple[Float[Tensor, "N"], Float[Tensor, "N 3"]]:
        """``(Δσ, Δrgb)`` at points (N, 3); ``d`` is accepted for the field contract and ignored."""
        if x.ndim != 2 or x.shape[-1] != 3:
            raise ValueError(f"x must be (N, 3) points, got shape {tuple(x.shape)}")
        out = self.raw(x)
        lo, hi = self.aabb[0].to(x), self.aabb[1].to(x)
        keep = ((x >= lo) & (x <= hi)).all(dim=-1).to(x.dtype)
        rw = region_weight(self.region, x)
        if rw is not None:
            keep = keep * rw
        out = out * keep[:, None]
        if self.max_change is not None:
            out = torch.cat([out[:, :1], squash_linf(out[:, 1:], self.max_change)], dim=-1)
        zero_s, zero_c = torch.zeros_like(out[:, 0]), torch.zeros_like(out[:, 1:])
        match self.mode:
            case "colour":
                return zero_s, out[:, 1:]
            case "density":
                return out[:, 0], zero_c
            case "both":
                return out[:, 0], out[:, 1:]
            case _:
                assert_never(self.mode)

    def delta_rgb(self, x: Float[Tensor, "N 3"]) -> Float[Tensor, "N 3"]:
        """View-independent colour Δ (N, 3) (what :mod:`codesign.bake` writes into a texture)."""
        return self.forward(x)[1]

    def grid_tv(self) -> Tensor:
        """Mean squared difference of neighbouring grid vertices over all open levels (smoothness prior)."""
        total = self.grids[0].new_zeros(())
        for k, g in enumerate(self.grids):
            tv = sum(((g.diff(dim=a)) ** 2).mean() for a in (2, 3, 4))
            total = total + self.window[k] * tv
        return total


class PerturbedField(nn.Module):
    """``base + perturbation`` with the base field's contract ``(x, d) -> (σ (N,), rgb (N, 3))``.

    The base's parameters are not touched (freeze them in the caller: ``base.requires_grad_(False)``); with
    ``base_grad=False`` the base is evaluated under ``torch.no_grad()`` in colour mode (cheaper, but then no
    gradient reaches ``x`` through the base, which pose refinement needs). With ``record=True`` the latest
    ``(Δσ, Δrgb)`` are kept in ``last_delta`` for budget terms over the sampled points (seed 001, eq. 1).
    """

    def __init__(
        self,
        base: nn.Module,
        perturbation: PerturbationField,
        *,
        log_gain: float = math.log(4.0),
        base_grad: bool = True,
        record: bool = False,
    ) -> None:
        super().__init__()
        self.base = base
        self.perturbation = perturbation
        self.log_gain = float(log_gain)
        self.base_grad = base_grad
        self.record = record
        self.last_delta: tuple[Tensor, Tensor] | None = None

    @property
    def aabb(self) -> Tensor:
        return self.perturbation.aabb if getattr(self.base, "aabb", None) is None else self.base.aabb

    def _base(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        if self.base_grad or self.perturbation.mode != "colour":
            return self.base(x, d)
        with torch.no_grad():
            return self.base(x, d)

    def forward(self, x: Float[Tensor, "N 3"], d: Float[Tensor, "N 3"]) -> tuple[Tensor, Tensor]:
        sigma, rgb = self._base(x, d)
        dsigma, drgb = self.perturbation(x)
        if self.record:
            self.last_delta = (dsigma, drgb)
        rgb = apply_delta(rgb, drgb.to(rgb.dtype))
        if self.perturbation.mode != "colour":
            sigma = apply_density_delta(sigma, dsigma.to(sigma.dtype), self.log_gain)
        return sigma, rgb

    def density(self, x: Float[Tensor, "N 3"]) -> Float[Tensor, "N"]:
        """Perturbed density (equals the base density in colour mode)."""
        if hasattr(self.base, "density"):
            sigma = self.base.density(x)
        else:
            sigma = self.base(x, torch.zeros_like(x))[0]
        if self.perturbation.mode == "colour":
            return sigma
        return apply_density_delta(sigma, self.perturbation(x)[0].to(sigma.dtype), self.log_gain)
