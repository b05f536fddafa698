"""Expectation over transformations: random frames, small object-pose jitter, photometric jitter.

The optimiser minimises the *expected* task loss over the variations a real capture would show, so that the
change found does not depend on one exact pose or exposure. Per draw:

* a frame, uniformly from the **optimisation** frames (held-out frames must never reach the sampler: pass
  ``heldout=`` and it raises when a held-out frame, by identity or name, is among ``frames``);
* the object's pose ``obj2cam' = Trans(t) · obj2cam · Rot(exp(w))``: a rotation about the object's own origin with
  ``w ~ N(0, σ_rot²)`` per component (σ_rot = ``pose_jitter_deg`` in radians) and a camera-frame translation
  ``t ~ N(0, σ_m²)`` per component (``pose_jitter_m``);
* photometric parameters for the composited image: per-channel white-balance gains ``g ~ U(1-W, 1+W)``,
  contrast ``c ~ U(1-C, 1+C)``, brightness offset ``b ~ U(-B, B)``, and Gaussian noise ``σ_n``; applied by
  :meth:`EOTSampler.photometric` as ``clip(c · (g ⊙ I) + b + n, 0, 1)`` with kornia's differentiable
  ``adjust_contrast``/``adjust_brightness`` (the clip is a camera's saturation; it passes no gradient where it
  clips).

Lighting EOT (opt-in, :class:`LightJitter`; the scene's views are unlit, but the change has to survive a lamp):
the *object's* pixels of a composite are relit, the background photo is left as it is.  A draw is, with
probability ``p``, an ambient term of a 4500-12000 K sky colour (level log-uniform in ``ambient``), a key light
(``key`` intensity, ``kelvin`` colour temperature) from a random direction on the camera's side and, with
probability ``fill_prob``, a weaker fill light; else the flat light (identity).  :func:`shade` is diffuse
shading of the object's sRGB colour (its albedo under the flat light) in linear light,
``srgb(clip(lin(rgb) * (ambient + sum_k colour_k max(0, n . l_k))))``, with camera-space normals ``n``;
:func:`relight_object` applies it to a composite given the object's premultiplied colour, opacity and normals.
Black-body colours come from :func:`codesign.colour.blackbody_rgb` (linear sRGB), brightest channel 1.

Everything is drawn from one ``torch.Generator`` seeded by ``seed`` on the CPU, so the same seed gives the same
draws on any device. Non-finite images are refused with a clear error before they reach the estimator.

Example:
    >>> from codesign.geometry.camera import Intrinsics
    >>> K = Intrinsics(fx=50.0, fy=50.0, cx=16.0, cy=16.0, width=32, height=32)
    >>> f = Frame(background=torch.rand(32, 32, 3), K=K, obj2cam=torch.eye(4), mask=torch.ones(32, 32), name="a")
    >>> s = EOTSampler([f], batch=2, pose_jitter_deg=2.0, brightness=0.1, seed=0)
    >>> draws = s.sample()
    >>> [d.frame_index for d in draws], tuple(s.photometric(f.background, draws[0]).shape)
    ([0, 0], (32, 32, 3))
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Iterator, Sequence

import kornia.enhance as ke
import torch
from torch import Tensor

from codesign.data.types import Frame, FrameSet
from codesign.geometry.lie import so3_exp

__all__ = [
    "EOTSampler",
    "EOTDraw",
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


@dataclass
class EOTDraw:
    """One draw: the frame with the jittered pose, its index in ``frames``, the pose change and photometric."""

    frame: Frame
    frame_index: int
    pose_delta: Tensor  # (4, 4) the change as a left factor: jittered obj2cam = pose_delta @ original obj2cam
    photometric: Photometric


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


class EOTSampler:
    """Draw batches of (frame, pose jitter, photometric jitter), deterministic by ``seed``.

    Args:
        frames: optimisation frames (a list, or a :class:`FrameSet` whose ``train`` part is used).
        batch: draws per :meth:`sample`.
        pose_jitter_deg: std of each axis-angle component of the object's rotation jitter, degrees.
        pose_jitter_m: std of each component of the object's translation jitter (camera frame), metres.
        brightness: half-width ``B`` of the additive brightness offset.
        contrast: half-width ``C`` of the contrast factor around 1.
        white_balance: half-width ``W`` of the per-channel gains around 1.
        noise_std: std of additive Gaussian pixel noise.
        seed: seed of the sampler's generator.
        heldout: held-out frames; the sampler refuses to start if any of them is among ``frames``.
    """

    def __init__(
        self,
        frames: Sequence[Frame] | FrameSet,
        *,
        batch: int = 1,
        pose_jitter_deg: float = 0.0,
        pose_jitter_m: float = 0.0,
        brightness: float = 0.0,
        contrast: float = 0.0,
        white_balance: float = 0.0,
        noise_std: float = 0.0,
        seed: int = 0,
        heldout: Sequence[Frame] | None = None,
    ) -> None:
        if isinstance(frames, FrameSet):
            heldout = list(frames.heldout) + list(heldout or [])
            frames = frames.train
        frames = list(frames)
        if not frames:
            raise ValueError("EOTSampler needs at least one optimisation frame, got none")
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        for name, v in dict(pose_jitter_deg=pose_jitter_deg, pose_jitter_m=pose_jitter_m, brightness=brightness,
                            contrast=contrast, white_balance=white_balance, noise_std=noise_std).items():
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")
        if contrast >= 1 or white_balance >= 1:
            raise ValueError("contrast and white_balance half-widths must be < 1 (factors stay positive)")
        if heldout:
            ids = {id(f) for f in heldout}
            names = {f.name for f in heldout if f.name}
            bad = [f.name or f"#{i}" for i, f in enumerate(frames) if id(f) in ids or (f.name and f.name in names)]
            if bad:
                raise ValueError(f"held-out frames must never reach the EOT sampler; found {bad[:5]} among frames")
        self.frames = frames
        self.batch = batch
        self.rot_std = math.radians(pose_jitter_deg)
        self.trans_std = float(pose_jitter_m)
        self.brightness, self.contrast, self.white_balance = float(brightness), float(contrast), float(white_balance)
        self.noise_std = float(noise_std)
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)

    def reset(self) -> None:
        """Restart the draw sequence from ``seed``."""
        self.generator = torch.Generator().manual_seed(self.seed)

    def _uniform(self, half: float, n: int = 1) -> Tensor:
        return (torch.rand(n, generator=self.generator, dtype=torch.float64) * 2.0 - 1.0) * half

    def _draw(self) -> EOTDraw:
        g = self.generator
        i = int(torch.randint(len(self.frames), (1,), generator=g))
        frame = self.frames[i]
        w = torch.randn(3, generator=g, dtype=torch.float64) * self.rot_std
        t = torch.randn(3, generator=g, dtype=torch.float64) * self.trans_std
        gains = 1.0 + self._uniform(self.white_balance, 3)
        contrast = 1.0 + float(self._uniform(self.contrast))
        brightness = float(self._uniform(self.brightness))
        noise_seed = int(torch.randint(2**31 - 1, (1,), generator=g))
        pose = frame.obj2cam
        R = torch.eye(4, dtype=torch.float64)
        R[:3, :3] = so3_exp(w)
        Tt = torch.eye(4, dtype=torch.float64)
        Tt[:3, 3] = t
        new = (Tt @ pose.to(torch.float64) @ R).to(pose.dtype)
        jittered = frame if (self.rot_std == 0 and self.trans_std == 0) else replace(frame, obj2cam=new)
        delta = new.to(torch.float64) @ torch.linalg.inv(pose.to(torch.float64))
        photo = Photometric(tuple(float(x) for x in gains), contrast, brightness, self.noise_std, noise_seed)
        return EOTDraw(jittered, i, delta.to(pose.dtype), photo)

    def sample(self) -> list[EOTDraw]:
        """One batch of ``batch`` draws."""
        return [self._draw() for _ in range(self.batch)]

    def __iter__(self) -> Iterator[list[EOTDraw]]:
        while True:
            yield self.sample()

    @staticmethod
    def photometric(image: Tensor, draw: EOTDraw, *, channel_dim: int = -1) -> Tensor:
        """Apply a draw's photometric jitter to its composited image (differentiable, finite-checked)."""
        return photometric_jitter(image, draw.photometric, channel_dim=channel_dim)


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
