"""Differentiable colour spaces and the CIEDE2000 colour difference.

Conventions: colours are sRGB-encoded in [0, 1] unless a name says ``linear``; Lab is CIE L*a*b* with the D65
white point and the 2° observer (L in [0, 100]), as :func:`kornia.color.rgb_to_lab` computes it. kornia's
``rgb_to_lab`` expects **sRGB** input (it removes the sRGB curve itself), so pass images as the estimator sees them.

Every function takes a ``dim`` argument naming the channel axis (``-1`` for (..., 3) colours and (H, W, 3) frames,
``-3`` or ``1`` for (B, 3, H, W) batches) and keeps the other axes.

CIEDE2000 follows Sharma, Wu and Dalal (2005), "The CIEDE2000 color-difference formula: implementation notes,
supplementary test data, and mathematical observations", including their rules for hue angle and mean hue when a
chroma is zero. It is written so that value and gradient are finite everywhere, including identical colours,
black and white (square roots and ``atan2`` get safe inputs on the branch that is not taken).

Example:
    >>> a = torch.tensor([[0.2, 0.4, 0.6]])
    >>> float(delta_e2000_rgb(a, a)[0])
    0.0
"""

from __future__ import annotations

import kornia.color as kc
import numpy as np
import torch
from torch import Tensor

__all__ = [
    "srgb_to_linear",
    "linear_to_srgb",
    "rgb_to_lab",
    "lab_to_rgb",
    "delta_e2000",
    "delta_e2000_rgb",
    "blackbody_rgb",
]


def _check(x: Tensor, dim: int, name: str) -> None:
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim == 0 or x.shape[dim] != 3:
        raise ValueError(f"{name} must have 3 channels on dim {dim}, got shape {tuple(x.shape)}")


def _via_kornia(fn, x: Tensor, dim: int, name: str) -> Tensor:
    """Apply a kornia (*, 3, H, W) colour function to a tensor with the channel on ``dim``."""
    _check(x, dim, name)
    y = fn(x.movedim(dim, -1)[..., None, None])
    return y[..., 0, 0].movedim(-1, dim)


def srgb_to_linear(rgb: Tensor, dim: int = -1) -> Tensor:
    """sRGB-encoded (..., 3) -> linear-light RGB (the IEC 61966-2-1 curve)."""
    return _via_kornia(kc.rgb_to_linear_rgb, rgb, dim, "rgb")


def linear_to_srgb(lin: Tensor, dim: int = -1) -> Tensor:
    """Linear-light RGB (..., 3) -> sRGB-encoded (gradient finite at 0)."""
    return _via_kornia(kc.linear_rgb_to_rgb, lin, dim, "linear rgb")


def rgb_to_lab(rgb: Tensor, dim: int = -1) -> Tensor:
    """sRGB in [0, 1] (..., 3) -> CIE Lab (D65); matches ``skimage.color.rgb2lab``."""
    return _via_kornia(kc.rgb_to_lab, rgb, dim, "rgb")


def lab_to_rgb(lab: Tensor, dim: int = -1, clip: bool = True) -> Tensor:
    """CIE Lab (D65) (..., 3) -> sRGB, clipped to [0, 1] unless ``clip=False``."""
    return _via_kornia(lambda t: kc.lab_to_rgb(t, clip=clip), lab, dim, "lab")


def _safe_sqrt(x: Tensor) -> Tensor:
    """sqrt with gradient 0 (a subgradient) at x <= 0 instead of inf/NaN; value exact for x > 0."""
    pos = x > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, x, torch.ones_like(x))), torch.zeros_like(x))


def _safe_atan2_deg(y: Tensor, x: Tensor) -> Tensor:
    """Hue angle in degrees [0, 360); 0 where x = y = 0 (Sharma's rule), gradient finite there."""
    zero = (x == 0) & (y == 0)
    h = torch.atan2(torch.where(zero, torch.zeros_like(y), y), torch.where(zero, torch.ones_like(x), x))
    h = torch.remainder(torch.rad2deg(h), 360.0)
    return torch.where(zero, torch.zeros_like(h), h)


def delta_e2000(
    lab1: Tensor, lab2: Tensor, dim: int = -1, *, kL: float = 1.0, kC: float = 1.0, kH: float = 1.0
) -> Tensor:
    """CIEDE2000 colour difference between Lab colours (..., 3) and (..., 3) (broadcast) -> (...).

    The maths (Sharma et al. 2005, eqs. 2-22): a is rescaled by ``1 + G`` with
    ``G = 0.5 (1 - sqrt(C̄^7 / (C̄^7 + 25^7)))``; then hue, chroma and lightness differences are weighted by
    ``S_L, S_C, S_H`` and the rotation term ``R_T`` in the blue region. Differentiable in both inputs; value and
    gradient finite at identical colours (gradient 0 there: ΔE is a norm-like kink at 0).
    """
    _check(lab1, dim, "lab1")
    _check(lab2, dim, "lab2")
    L1, a1, b1 = lab1.movedim(dim, -1).unbind(-1)
    L2, a2, b2 = lab2.movedim(dim, -1).unbind(-1)
    L1, a1, b1, L2, a2, b2 = torch.broadcast_tensors(L1, a1, b1, L2, a2, b2)
    p25_7 = 25.0**7

    C1 = _safe_sqrt(a1 * a1 + b1 * b1)
    C2 = _safe_sqrt(a2 * a2 + b2 * b2)
    Cbar7 = (0.5 * (C1 + C2)) ** 7
    G = 0.5 * (1.0 - _safe_sqrt(Cbar7 / (Cbar7 + p25_7)))
    a1p, a2p = (1.0 + G) * a1, (1.0 + G) * a2
    C1p = _safe_sqrt(a1p * a1p + b1 * b1)
    C2p = _safe_sqrt(a2p * a2p + b2 * b2)
    h1p = _safe_atan2_deg(b1, a1p)
    h2p = _safe_atan2_deg(b2, a2p)

    dLp = L2 - L1
    dCp = C2p - C1p
    chroma_zero = (C1p * C2p) == 0
    dh = h2p - h1p
    dh = torch.where(dh > 180.0, dh - 360.0, torch.where(dh < -180.0, dh + 360.0, dh))
    dh = torch.where(chroma_zero, torch.zeros_like(dh), dh)
    dHp = 2.0 * _safe_sqrt(C1p * C2p) * torch.sin(torch.deg2rad(0.5 * dh))

    Lbarp = 0.5 * (L1 + L2)
    Cbarp = 0.5 * (C1p + C2p)
    hsum = h1p + h2p
    far = (h1p - h2p).abs() > 180.0
    hbarp = torch.where(far, torch.where(hsum < 360.0, 0.5 * (hsum + 360.0), 0.5 * (hsum - 360.0)), 0.5 * hsum)
    hbarp = torch.where(chroma_zero, hsum, hbarp)

    rad = torch.deg2rad
    T = (
        1.0
        - 0.17 * torch.cos(rad(hbarp - 30.0))
        + 0.24 * torch.cos(rad(2.0 * hbarp))
        + 0.32 * torch.cos(rad(3.0 * hbarp + 6.0))
        - 0.20 * torch.cos(rad(4.0 * hbarp - 63.0))
    )
    dtheta = 30.0 * torch.exp(-(((hbarp - 275.0) / 25.0) ** 2))
    Cbarp7 = Cbarp**7
    RC = 2.0 * _safe_sqrt(Cbarp7 / (Cbarp7 + p25_7))
    l50 = (Lbarp - 50.0) ** 2
    SL = 1.0 + 0.015 * l50 / torch.sqrt(20.0 + l50)
    SC = 1.0 + 0.045 * Cbarp
    SH = 1.0 + 0.015 * Cbarp * T
    RT = -torch.sin(rad(2.0 * dtheta)) * RC

    tL = dLp / (kL * SL)
    tC = dCp / (kC * SC)
    tH = dHp / (kH * SH)
    # The radicand is a positive-definite quadratic form (|R_T| < 2); clamp only guards rounding.
    return _safe_sqrt((tL * tL + tC * tC + tH * tH + RT * tC * tH).clamp_min(0.0))


def delta_e2000_rgb(rgb1: Tensor, rgb2: Tensor, dim: int = -1) -> Tensor:
    """CIEDE2000 between sRGB colours in [0, 1] (..., 3) -> (...); differentiable."""
    return delta_e2000(rgb_to_lab(rgb1, dim), rgb_to_lab(rgb2, dim), dim)


# ------------------------------------------------------------------------------------------------ light colour


def _cie1931_xyz(lam_nm: np.ndarray) -> np.ndarray:
    """CIE 1931 2-degree colour matching functions (N, 3), the multi-lobe Gaussian fit of Wyman, Sloan and
    Shirley (2013), accurate to about 1% of the peak -- ample for a light's colour."""

    def g(x: np.ndarray, mu: float, s1: float, s2: float) -> np.ndarray:
        return np.exp(-0.5 * ((x - mu) / np.where(x < mu, s1, s2)) ** 2)

    x = 1.056 * g(lam_nm, 599.8, 37.9, 31.0) + 0.362 * g(lam_nm, 442.0, 16.0, 26.7) - 0.065 * g(lam_nm, 501.1, 20.4, 26.2)
    y = 0.821 * g(lam_nm, 568.8, 46.9, 40.5) + 0.286 * g(lam_nm, 530.9, 16.3, 31.1)
    z = 1.217 * g(lam_nm, 437.0, 11.8, 36.0) + 0.681 * g(lam_nm, 459.0, 26.0, 13.8)
    return np.stack([x, y, z], axis=-1)


# XYZ (D65) -> linear sRGB (IEC 61966-2-1).
_XYZ_TO_SRGB = np.array(
    [[3.2404542, -1.5371385, -0.4985314], [-0.9692660, 1.8760108, 0.0415560], [0.0556434, -0.2040259, 1.0572252]]
)


def blackbody_rgb(kelvin: float) -> tuple[float, float, float]:
    """Linear-sRGB colour of a black body at ``kelvin``, scaled to luminance Y = 1 (out-of-gamut parts clipped).

    Planck's law integrated against the CIE 1931 matching functions over 360-830 nm.  6500 K is near white,
    3200 K (tungsten) is orange, 9000 K (overcast sky) is blue.
    """
    if not kelvin > 0:
        raise ValueError(f"kelvin={kelvin} must be positive")
    lam = np.linspace(360.0, 830.0, 471)
    lam_m = lam * 1e-9
    c2 = 1.4387769e-2  # second radiation constant h c / k_B, m K
    planck = 1.0 / (lam_m**5 * np.expm1(c2 / (lam_m * kelvin)))
    xyz = (_cie1931_xyz(lam) * planck[:, None]).sum(0)
    rgb = np.clip(_XYZ_TO_SRGB @ (xyz / xyz[1]), 0.0, None)
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]))
