"""Budget terms: how much the object's appearance may change, as penalties, bounds and projections.

Each term is a small class with plain keyword arguments and a ``value(...)`` method on explicit tensors; calling
it on a :class:`BudgetInputs` picks the tensors it needs and returns ``weight · value``. :class:`Budget` sums
named terms and returns a dict ``{name: weighted term, ..., "total": sum}``. Terms:

* :class:`PerturbationNorm` — seed 001 eq. 1, ``λ ‖Δ‖``: the Euclidean norm of the perturbation's output over
  the sampled points (optionally weighted by their compositing weights, or as an RMS).
* :class:`LinfBound` — L∞ bound ``|I_after - I_before| <= ε`` per channel on the effective sRGB change: as a
  hinge penalty, as a clamp of the composite (hard projection of the image), or as the exact reparametrisation
  ``PerturbationField(max_change=ε)`` (:func:`~codesign.fields.perturbation.squash_linf`), the preferred way.
* :class:`DeltaE2000Budget` — mean CIEDE2000 over object pixels between the before and after images; penalty
  ``w · mean`` or, with ``max_mean``, the hinge ``w · relu(mean - max_mean)²`` (a soft bound).
* :class:`TotalVariation` — smoothness: mean absolute (anisotropic) TV of the rendered change image inside the
  mask, or the perturbation's own grid TV.
* :class:`PalettePenalty` — printability: mean distance of each changed object colour to the *nearest* colour of
  a given palette (sRGB (P, 3)), measured in CIE Lab (ΔE76, smooth) or CIEDE2000.
* :class:`PrintGamutPenalty` — a stated proxy for an ink gamut: changed colours must have Lab lightness in
  ``[l_min, l_max]`` and chroma ``<= max_chroma``; squared hinge on the excess (sRGB validity itself is
  guaranteed by ``apply_delta``).

Images are (..., H, W, 3) sRGB in [0, 1] with masks (..., H, W); non-finite inputs raise a ``ValueError``.

Example:
    >>> budget = Budget(norm=PerturbationNorm(weight=1e-6), de=DeltaE2000Budget(weight=0.1, max_mean=2.0))
    >>> terms = budget(BudgetInputs(delta=torch.zeros(10, 3), before=torch.rand(4, 4, 3)))
    >>> sorted(terms)
    ['de', 'norm', 'total']
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import torch
from jaxtyping import Float
from torch import Tensor
from typing_extensions import assert_never

from codesign.colour import delta_e2000, rgb_to_lab

__all__ = [
    "BudgetInputs",
    "BudgetTerm",
    "Budget",
    "PerturbationNorm",
    "LinfBound",
    "DeltaE2000Budget",
    "TotalVariation",
    "PalettePenalty",
    "PrintGamutPenalty",
    "masked_mean",
]


def _finite(x: Tensor, name: str) -> Tensor:
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} has NaN/inf values; check the render and the perturbation's learning rate")
    return x


def _safe_sqrt(x: Tensor) -> Tensor:
    """sqrt with gradient 0 at 0 (where ‖Δ‖ has a kink and the plain sqrt's gradient is 0·inf = NaN)."""
    pos = x > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, x, torch.ones_like(x))), torch.zeros_like(x))


def masked_mean(values: Float[Tensor, "..."], mask: Float[Tensor, "..."] | None) -> Tensor:
    """Mean of ``values`` weighted by ``mask`` (all ones if None); 0 for an empty mask (no object, no cost)."""
    if mask is None:
        return values.mean()
    m = mask.to(values.dtype).expand_as(values)
    # Divide by at least one pixel's weight: an empty mask gives 0, not 0/0.
    return (values * m).sum() / m.sum().clamp_min(1.0)


@dataclass
class BudgetInputs:
    """What the budget terms may look at; leave unknown fields None (terms that need them raise).

    Attributes:
        delta: (N, 3) perturbation output Δrgb at sampled points.
        weights: (N,) compositing weights of those points (cache) or None.
        before: (..., H, W, 3) composite with the unperturbed object.
        after: (..., H, W, 3) composite with the perturbation.
        mask: (..., H, W) object pixels (GT mask or render opacity).
        perturbation: the perturbation module (for grid TV).
    """

    delta: Tensor | None = None
    weights: Tensor | None = None
    before: Tensor | None = None
    after: Tensor | None = None
    mask: Tensor | None = None
    perturbation: Any = None

    def need(self, *names: str, term: str) -> list[Tensor]:
        out = []
        for n in names:
            v = getattr(self, n)
            if v is None:
                raise ValueError(f"budget term {term} needs BudgetInputs.{n}, which is None")
            out.append(v)
        return out


@runtime_checkable
class BudgetTerm(Protocol):
    """Anything with a ``weight`` that maps :class:`BudgetInputs` to a scalar weighted term."""

    weight: float

    def __call__(self, inp: BudgetInputs) -> Tensor: ...


class PerturbationNorm:
    """``weight · ‖Δ‖`` over sampled points (seed 001, eq. 1).

    ``reduce="norm"``: ``sqrt(Σ_i ‖Δ_i‖²)`` (the seed's Euclidean norm; grows with the number of points);
    ``"rms"``: ``sqrt(Σ_i w_i ‖Δ_i‖² / Σ_i w_i)`` (weights default to 1; independent of the sample count).
    """

    def __init__(self, *, weight: float = 1e-6, reduce: Literal["norm", "rms"] = "norm") -> None:
        self.weight, self.reduce = float(weight), reduce

    def value(self, delta: Float[Tensor, "N 3"], weights: Float[Tensor, "N"] | None = None) -> Tensor:
        sq = _finite(delta, "perturbation output Δ").pow(2).sum(dim=-1)
        match self.reduce:
            case "norm":
                return _safe_sqrt(sq.sum() if weights is None else (weights * sq).sum())
            case "rms":
                w = torch.ones_like(sq) if weights is None else weights.to(sq)
                return _safe_sqrt((w * sq).sum() / w.sum().clamp_min(torch.finfo(sq.dtype).eps))
            case _:
                assert_never(self.reduce)

    def __call__(self, inp: BudgetInputs) -> Tensor:
        (delta,) = inp.need("delta", term="PerturbationNorm")
        return self.weight * self.value(delta, inp.weights)


class LinfBound:
    """L∞ bound ``eps`` on the effective per-channel change of the composite.

    ``value`` is the squared hinge ``mean(relu(|after - before| - eps)²)`` (0 inside the bound);
    :meth:`project` clamps the after image into ``before ± eps`` (a hard projection of the image: no gradient
    where it clips); for an exact bound on the field use ``PerturbationField(max_change=eps)``.
    """

    def __init__(self, *, eps: float = 8.0 / 255.0, weight: float = 1.0) -> None:
        if not 0.0 < eps < 1.0:
            raise ValueError(f"LinfBound eps must be in (0, 1) sRGB units, got {eps}")
        self.eps, self.weight = float(eps), float(weight)

    def value(self, before: Tensor, after: Tensor, mask: Tensor | None = None) -> Tensor:
        excess = torch.relu((_finite(after, "after image") - before).abs() - self.eps).pow(2).sum(dim=-1)
        return masked_mean(excess, mask)

    def project(self, before: Tensor, after: Tensor) -> Tensor:
        return torch.maximum(torch.minimum(after, before + self.eps), before - self.eps).clamp(0.0, 1.0)

    def __call__(self, inp: BudgetInputs) -> Tensor:
        before, after = inp.need("before", "after", term="LinfBound")
        return self.weight * self.value(before, after, inp.mask)


class DeltaE2000Budget:
    """Mean CIEDE2000 between before/after over object pixels: ``w·mean`` or ``w·relu(mean - max_mean)²``.

    ``max_pixel``: also ``w·mean_i relu(ΔE_i - max_pixel)²`` over object pixels, a soft bound on the *largest*
    changes (a mean bound alone lets the change concentrate into a few strongly recoloured patches).
    """

    def __init__(self, *, weight: float = 1.0, max_mean: float | None = None, max_pixel: float | None = None) -> None:
        self.weight, self.max_mean, self.max_pixel = float(weight), max_mean, max_pixel

    @staticmethod
    def mean_delta_e(before: Tensor, after: Tensor, mask: Tensor | None = None) -> Tensor:
        """Mean ΔE2000 over the mask's pixels (the change's perceptual size, also a reported metric)."""
        de = delta_e2000(rgb_to_lab(before), rgb_to_lab(_finite(after, "after image")))
        return masked_mean(de, mask)

    def value(self, before: Tensor, after: Tensor, mask: Tensor | None = None) -> Tensor:
        de = delta_e2000(rgb_to_lab(before), rgb_to_lab(_finite(after, "after image")))
        m = masked_mean(de, mask)
        out = m if self.max_mean is None else torch.relu(m - self.max_mean).pow(2)
        if self.max_pixel is not None:
            out = out + masked_mean(torch.relu(de - self.max_pixel).pow(2), mask)
        return out

    def __call__(self, inp: BudgetInputs) -> Tensor:
        before, after = inp.need("before", "after", term="DeltaE2000Budget")
        return self.weight * self.value(before, after, inp.mask)


class TotalVariation:
    """Smoothness of the change: ``on="image"`` mean |∇(after - before)| inside the mask; ``"grid"`` grid TV."""

    def __init__(self, *, weight: float = 1.0, on: Literal["image", "grid"] = "image") -> None:
        self.weight, self.on = float(weight), on

    @staticmethod
    def image_tv(change: Float[Tensor, "... H W 3"], mask: Float[Tensor, "... H W"] | None = None) -> Tensor:
        dv = (change[..., 1:, :, :] - change[..., :-1, :, :]).abs().sum(-1)
        du = (change[..., :, 1:, :] - change[..., :, :-1, :]).abs().sum(-1)
        mv = mu = None
        if mask is not None:
            # A difference counts when both of its pixels are object pixels.
            mv = mask[..., 1:, :] * mask[..., :-1, :]
            mu = mask[..., :, 1:] * mask[..., :, :-1]
        return masked_mean(dv, mv) + masked_mean(du, mu)

    def __call__(self, inp: BudgetInputs) -> Tensor:
        match self.on:
            case "image":
                before, after = inp.need("before", "after", term="TotalVariation")
                return self.weight * self.image_tv(_finite(after, "after image") - before, inp.mask)
            case "grid":
                if inp.perturbation is None or not hasattr(inp.perturbation, "grid_tv"):
                    raise ValueError("TotalVariation(on='grid') needs BudgetInputs.perturbation with grid_tv()")
                return self.weight * inp.perturbation.grid_tv()
            case _:
                assert_never(self.on)


class PalettePenalty:
    """Mean distance of changed object colours to the nearest palette colour (sRGB palette (P, 3)).

    ``metric="lab"``: Euclidean Lab distance (ΔE76), ``"de2000"``: CIEDE2000. Only pixels that changed by more
    than ``min_change`` (max channel) count, so unchanged original artwork is not pulled to the palette.
    """

    def __init__(
        self, palette: Tensor, *, weight: float = 1.0, metric: Literal["lab", "de2000"] = "lab",
        min_change: float = 1.0 / 255.0,
    ) -> None:
        palette = torch.as_tensor(palette, dtype=torch.float32)
        if palette.ndim != 2 or palette.shape[-1] != 3 or palette.shape[0] < 1:
            raise ValueError(f"palette must be (P, 3) sRGB colours, got shape {tuple(palette.shape)}")
        if palette.min() < 0 or palette.max() > 1:
            raise ValueError("palette colours must be sRGB in [0, 1]")
        self.palette, self.weight, self.metric, self.min_change = palette, float(weight), metric, float(min_change)

    def distance(self, colours: Float[Tensor, "... 3"]) -> Float[Tensor, "..."]:
        """Distance of each colour to its nearest palette colour."""
        lab = rgb_to_lab(colours)
        pal = rgb_to_lab(self.palette.to(colours))
        match self.metric:
            case "lab":
                d = _safe_sqrt((lab[..., None, :] - pal).pow(2).sum(-1))
            case "de2000":
                d = delta_e2000(lab[..., None, :], pal)
            case _:
                assert_never(self.metric)
        return d.min(dim=-1).values

    def value(self, before: Tensor, after: Tensor, mask: Tensor | None = None) -> Tensor:
        changed = ((_finite(after, "after image") - before).abs().amax(-1) > self.min_change).to(after.dtype)
        m = changed if mask is None else changed * mask.to(after.dtype)
        return masked_mean(self.distance(after), m)

    def __call__(self, inp: BudgetInputs) -> Tensor:
        before, after = inp.need("before", "after", term="PalettePenalty")
        return self.weight * self.value(before, after, inp.mask)


class PrintGamutPenalty:
    """Squared hinge on Lab lightness outside ``[l_min, l_max]`` and chroma above ``max_chroma`` (object pixels)."""

    def __init__(self, *, weight: float = 1.0, l_min: float = 5.0, l_max: float = 95.0, max_chroma: float = 80.0):
        self.weight, self.l_min, self.l_max, self.max_chroma = float(weight), l_min, l_max, max_chroma

    def value(self, after: Tensor, mask: Tensor | None = None) -> Tensor:
        lab = rgb_to_lab(_finite(after, "after image"))
        L, a, b = lab.unbind(-1)
        chroma = _safe_sqrt(a * a + b * b)
        ex = torch.relu(self.l_min - L).pow(2) + torch.relu(L - self.l_max).pow(2)
        ex = ex + torch.relu(chroma - self.max_chroma).pow(2)
        return masked_mean(ex, mask)

    def __call__(self, inp: BudgetInputs) -> Tensor:
        (after,) = inp.need("after", term="PrintGamutPenalty")
        return self.weight * self.value(after, inp.mask)


class Budget:
    """Named budget terms; ``budget(inputs) -> {name: weighted term, ..., "total": Σ}``.

    ``after`` defaults to ``before`` when only ``before`` is given (the step-0 budget is then exactly 0).
    """

    def __init__(self, **terms: BudgetTerm) -> None:
        for name, t in terms.items():
            if not callable(t):
                raise ValueError(f"budget term {name!r} must be callable on BudgetInputs, got {type(t).__name__}")
            if name == "total":
                raise ValueError("'total' is reserved for the sum of the budget terms")
        self.terms = dict(terms)

    def __call__(self, inp: BudgetInputs) -> dict[str, Tensor]:
        if inp.after is None and inp.before is not None:
            inp = BudgetInputs(inp.delta, inp.weights, inp.before, inp.before, inp.mask, inp.perturbation)
        out = {name: t(inp) for name, t in self.terms.items()}
        zero = torch.zeros(())
        out["total"] = sum(out.values(), zero) if out else zero
        return out
