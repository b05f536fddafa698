"""Expectation over transformations: the photometric and lighting models of the co-design's EOT.

The optimiser minimises the *expected* task loss over the variations a real capture would show, so that the
change found does not depend on one exact pose or exposure. The draws are made by
:class:`codesign.optim.problem.CodesignObjective` from the optimisation frames only (held-out frames are refused
by :func:`codesign.data.types.check_no_heldout`); per composite:

* the object's pose jitter, :func:`codesign.optim.problem.jitter_pose`: ``obj2cam · exp(ξ)``, a rigid motion
  of the object about its own origin with ``ξ`` Gaussian per component (translation std ``pose_jitter_m``
  metres, rotation std ``pose_jitter_deg``);
* photometric parameters (:class:`Photometric`, drawn by :class:`codesign.optim.problem.PhotometricJitter`):
  per-channel white-balance gains ``g ~ U(1-W, 1+W)``, contrast ``c ~ U(1-C, 1+C)``, brightness offset
  ``b ~ U(-B, B)``, and Gaussian noise ``σ_n``; applied by :func:`photometric_jitter` as
  ``clip(c · (g ⊙ I) + b + n, 0, 1)`` with kornia's differentiable ``adjust_contrast``/``adjust_brightness``
  (the clip is a camera's saturation; it passes no gradient where it clips).

Lighting EOT (opt-in, :class:`LightJitter`; the scene's views are unlit, but the change has to survive a lamp):
the *object's* pixels of a composite are relit, the background photo is left as it is.  A draw is, with
probability ``p``, an ambient term of a 4500-12000 K sky colour (level log-uniform in ``ambient``), a key light
(``key`` intensity, ``kelvin`` colour temperature) from a random direction on the camera's side and, with
probability ``fill_prob``, a weaker fill light; else the flat light (identity).  :func:`shade` is diffuse
shading of the object's sRGB colour (its albedo under the flat light) in linear light,
``srgb(clip(lin(rgb) * (ambient + sum_k colour_k max(0, n . l_k))))``, with camera-space normals ``n``;
:func:`relight_object` applies it to a composite given the object's premultiplied colour, opacity and normals.
Black-body colours come from :func:`codesign.colour.blackbody_rgb` (linear sRGB), brightest channel 1.

Every draw comes from a ``torch.Generator`` on the CPU, so the same seed gives the same draws on any device.
Non-finite images are refused with a clear error before they reach the estimator.

Example:
    >>> img = torch.full((4, 4, 3), 0.4)
    >>> photometric_jitter(img, Photometric(contrast=0.5, brightness=0.1))[0, 0].tolist()
    [0.30000001192092896, 0.30000001192092896, 0.30000001192092896]
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import kornia.enhance as ke
import torch
from torch import Tensor

__all__ = [
    "Photometric",
    "photometric_jitter",
    "check_finite_image",
    "blackbody",
    "Lighting",
    "LightJitter",
    "shade",
    "relight_object",
]


@dataclass(frozen=True)
class Photometric:
    """Photometric jitter of one draw (identity by default): gains (3,), contrast, brightness, noise seed/std."""

    gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    contrast: float = 1.0
    brightness: float = 0.0
    noise_std: float = 0.0
    noise_seed: int = 0

    @property
    def is_identity(self) -> bool:
        return self.gains == (1.0, 1.0, 1.0) and self.contrast == 1.0 and self.brightness == 0.0 and self.noise_std == 0


def check_finite_image(image: Tensor, name: str = "image") -> Tensor:
    """Raise a one-line ``ValueError`` when ``image`` has NaN/inf (the estimator must never see them)."""
    if not bool(torch.isfinite(image).all()):
        n = int((~torch.isfinite(image)).sum())
        raise ValueError(f"{name} has {n} NaN/inf values before the estimator; check the render and the step size")
    return image


def photometric_jitter(image: Tensor, p: Photometric, *, channel_dim: int = -1) -> Tensor:
    """Apply :class:`Photometric` to an sRGB image (channel on ``channel_dim``), differentiably; see module doc."""
    check_finite_image(image, "composite")
    if p.is_identity:
        return image
    x = image.movedim(channel_dim, -3)  # kornia layout (*, 3, H, W)
    gains = torch.tensor(p.gains, dtype=x.dtype, device=x.device)[:, None, None]
    x = x * gains
    x = ke.adjust_contrast(x, p.contrast, clip_output=False)
    x = ke.adjust_brightness(x, p.brightness, clip_output=False)
    if p.noise_std > 0:
        g = torch.Generator().manual_seed(p.noise_seed)
        x = x + (torch.randn(x.shape, generator=g, dtype=x.dtype) * p.noise_std).to(x.device)
    return x.clamp(0.0, 1.0).movedim(-3, channel_dim)


def blackbody(kelvin: float) -> tuple[float, float, float]:
    """Linear-sRGB colour of a black body at 2000-12000 K (:func:`codesign.colour.blackbody_rgb`), rescaled to
    a brightest channel of 1."""
    from codesign.colour import blackbody_rgb

    if not 2000.0 <= kelvin <= 12000.0:
        raise ValueError(f"kelvin={kelvin} must be within 2000-12000 K")
    c = blackbody_rgb(kelvin)
    return tuple(float(x / max(c)) for x in c)  # type: ignore[return-value]


@dataclass(frozen=True)
class Lighting:
    """One lighting draw: linear-RGB ambient (3,) and directional lights ((direction toward the light (3,), camera
    frame, OpenGL axes, +z toward the camera), colour (3,)).  The default is the flat light (identity)."""

    ambient: tuple[float, float, float] = (1.0, 1.0, 1.0)
    lights: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = ()

    @property
    def is_identity(self) -> bool:
        return self.ambient == (1.0, 1.0, 1.0) and not self.lights


@dataclass(frozen=True)
class LightJitter:
    """Ranges of the lighting EOT (module docs); ``p = 0`` (the default) is off."""

    p: float = 0.0
    ambient: tuple[float, float] = (0.1, 0.8)
    key: tuple[float, float] = (0.4, 1.1)
    fill: tuple[float, float] = (0.1, 0.5)
    fill_prob: float = 0.4
    kelvin: tuple[float, float] = (2700.0, 9500.0)
    sky_kelvin: tuple[float, float] = (4500.0, 12000.0)

    def __post_init__(self) -> None:
        if not 0.0 <= self.p <= 1.0 or not 0.0 <= self.fill_prob <= 1.0:
            raise ValueError(f"LightJitter: p={self.p} and fill_prob={self.fill_prob} must be probabilities in [0, 1]")
        for name in ("ambient", "key", "fill", "kelvin", "sky_kelvin"):
            lo, hi = getattr(self, name)
            if not (0.0 < lo <= hi and math.isfinite(hi)):
                raise ValueError(f"LightJitter.{name}={(lo, hi)} must be a finite range 0 < lo <= hi")
        for name in ("kelvin", "sky_kelvin"):
            lo, hi = getattr(self, name)
            if lo < 2000.0 or hi > 12000.0:
                raise ValueError(f"LightJitter.{name}={(lo, hi)} must lie within 2000-12000 K")

    @property
    def active(self) -> bool:
        return self.p > 0.0

    def draw(self, generator: torch.Generator) -> Lighting:
        """One :class:`Lighting`, drawn from ``generator`` (the same number of draws whether lit or not)."""
        u = torch.rand(8, generator=generator, dtype=torch.float64).tolist()
        dirs = torch.randn(2, 3, generator=generator, dtype=torch.float64)
        if u[0] >= self.p:
            return Lighting()
        uni = lambda r, x: r[0] + (r[1] - r[0]) * x  # noqa: E731
        level = math.exp(uni((math.log(self.ambient[0]), math.log(self.ambient[1])), u[1]))
        ambient = tuple(level * c for c in blackbody(uni(self.sky_kelvin, u[2])))
        lights = []
        for k in range(1 if u[3] >= self.fill_prob else 2):
            d = dirs[k].clone()
            d[2] = d[2].abs() + 0.2
            d = d / d.norm()
            weight = uni(self.key if k == 0 else self.fill, u[4 + k])
            colour = tuple(weight * c for c in blackbody(uni(self.kelvin, u[6 + k])))
            lights.append((tuple(float(x) for x in d), colour))
        return Lighting(ambient, tuple(lights))  # type: ignore[arg-type]


def shade(rgb: Tensor, normals: Tensor, lighting: Lighting) -> Tensor:
    """Diffuse shading of sRGB albedo (..., 3) with camera-space unit normals (..., 3); see the module docs.

    Differentiable w.r.t. ``rgb``; the identity lighting returns ``rgb`` itself.
    """
    from codesign.colour import linear_to_srgb, srgb_to_linear

    if lighting.is_identity:
        return rgb
    if normals.shape != rgb.shape:
        raise ValueError(f"normals {tuple(normals.shape)} must match rgb {tuple(rgb.shape)}")
    irr = torch.tensor(lighting.ambient, dtype=rgb.dtype, device=rgb.device).expand_as(rgb)
    for d, c in lighting.lights:
        cos = (normals.to(rgb) * torch.tensor(d, dtype=rgb.dtype, device=rgb.device)).sum(-1, keepdim=True).clamp_min(0.0)
        irr = irr + cos * torch.tensor(c, dtype=rgb.dtype, device=rgb.device)
    # The clamps keep the result a camera's (saturated) sRGB value; linear_to_srgb's gradient is finite at 0.
    return linear_to_srgb((srgb_to_linear(rgb.clamp(0.0, 1.0)) * irr).clamp(0.0, 1.0))


def relight_object(image: Tensor, rgb: Tensor, opacity: Tensor, normals: Tensor, box_slices, lighting: Lighting) -> Tensor:
    """Relight the object in a composite (H, W, 3): ``rgb`` (h, w, 3) is its premultiplied colour and ``opacity``
    (h, w) its opacity inside the pixel box ``box_slices`` (a (rows, cols) slice pair), ``normals`` (h, w, 3)
    its camera-space normals.  The box becomes ``image + opacity * (shade(rgb / opacity) - rgb / opacity)``,
    i.e. the relit object over the same background; pixels the object does not cover are unchanged."""
    if lighting.is_identity:
        return image
    a = opacity[..., None]
    covered = a > 1e-4
    straight = torch.where(covered, rgb / a.clamp_min(1e-4), torch.zeros_like(rgb))
    change = torch.where(covered, a * (shade(straight, normals, lighting) - straight), torch.zeros_like(rgb))
    out = image.clone()
    out[box_slices] = image[box_slices] + change
    return out.clamp(0.0, 1.0)
