"""Differentiable Mitsuba backend: optimise the mesh's UV texture itself, through physically based renders.

The texture is a torch tensor; each frame's Mitsuba scene (:func:`codesign.crosscheck.mitsuba.mitsuba_scene`)
reads it as its bitmap's data through ``mi.traverse``, and ``@dr.wrap(source="torch", target="drjit")`` stitches
Mitsuba's derivative into torch's autograd graph, so a torch estimator and a torch loss backpropagate into the
texel values.  Needs the ``llvm_ad_rgb`` variant (LLVM >= 19); with only ``scalar_rgb`` it raises.

The change is parametrised smoothly: a zero-initialised ``delta`` (h, w, 3) at ``1/delta_scale`` of the texture's
resolution is upsampled bilinearly (``align_corners=False``, so it is one continuous field on the UV square,
whatever the resolution it is sampled at) and added in sRGB:

    texture_after = clamp(texture + up(delta), 0, 1),      linear = srgb_to_linear(texture_after),

    loss = loss_fn(prob, masks) + budget_lambda * mean(up(delta)^2) + delta_e_lambda * mean(dE2000(texture, texture_after))

or, with ``TexturePenalty(budget=...)`` (the NeRF backend's :class:`~codesign.optim.constraints.Budget`),
``loss_fn + budget(before, after composites)``, where ``before`` renders the unchanged texture with the same Monte
Carlo seed.  The expectation over transformations can match the NeRF backend's too (:class:`TextureEOT`):
``batch_frames`` random (frame, pose variant) pairs per step, ``pose_variants`` cached object-pose jitters per
frame, ``photometric`` colour jitter.

Gradient modes (:data:`GradMode`) of the renders (Mitsuba's ``direct`` integrator):

* ``"unbiased"`` -- ``mi.render(..., seed, seed_grad)``: the derivative pass uses its own random numbers, as
  Mitsuba recommends for optimisation.
* ``"replay"`` -- naive AD through the integrator's primal render with the *same* seed: the exact derivative of
  that one Monte Carlo image, which is what a finite-difference check compares to.

Example:
    >>> from codesign.data.procedural import make_can
    >>> r = DifferentiableRender(make_can(), K, pose, texture_shape=(64, 64), spp=4)  # doctest: +SKIP
    >>> rgba = r(torch.full((64, 64, 3), 0.5, requires_grad=True), seed=0)  # (H, W, 4), differentiable  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, assert_never

import numpy as np
import torch
import torch.nn.functional as F
import trimesh
from PIL import Image
from torch import Tensor

from codesign.colour import delta_e2000_rgb, linear_to_srgb, srgb_to_linear
from codesign.crosscheck.compare import mask_iou
from codesign.crosscheck.mitsuba import has_ad_variant, mesh_texture, mitsuba_module, mitsuba_scene, texture_array, texture_param_key
from codesign.data.types import Frame
from codesign.geometry.camera import Intrinsics

__all__ = ["GradMode", "DifferentiableRender", "composite_srgb", "upsample_delta", "optimize_texture",
           "TextureSchedule", "TexturePenalty", "TextureEOT"]

GradMode = Literal["unbiased", "replay"]


def _require_ad() -> tuple[Any, Any]:
    mi, dr = mitsuba_module()
    if not has_ad_variant():
        raise RuntimeError(
            f"differentiable Mitsuba rendering needs the llvm_ad_rgb variant, but this process runs {mi.variant()} "
            "(Dr.Jit found no LLVM >= 19: install libllvm19, e.g. apt-get install libllvm19)"
        )
    return mi, dr


class DifferentiableRender:
    """One camera's Mitsuba scene whose texture is a torch tensor; ``__call__`` is differentiable w.r.t. it.

    Args:
        mesh: UV-mapped triangle mesh (object frame).
        K, obj2cam: the frame's intrinsics and object-to-camera pose (OpenGL axes).
        texture_shape: (H, W) of the linear textures that will be passed in.
        light: a named light of :mod:`codesign.crosscheck.mitsuba`.
        spp: samples per pixel of each call (Mitsuba's ``direct`` integrator).
        mode: see :data:`GradMode`.

    ``__call__(texture_linear (H, W, 3), seed) -> (h, w, 4)`` premultiplied linear RGB and alpha of the
    ``K.height x K.width`` image; only the RGB carries gradient (alpha does not depend on the texture).
    """

    def __init__(
        self,
        mesh: trimesh.Trimesh,
        K: Intrinsics,
        obj2cam: Tensor | np.ndarray,
        *,
        texture_shape: tuple[int, int],
        light: str = "uniform",
        spp: int = 8,
        mode: GradMode = "unbiased",
    ) -> None:
        mi, dr = _require_ad()
        h, w = int(texture_shape[0]), int(texture_shape[1])
        if h < 1 or w < 1:
            raise ValueError(f"texture_shape={texture_shape} must be positive (H, W)")
        placeholder = np.full((h, w, 3), 0.5, np.float32)
        scene_dict = mitsuba_scene(mesh, placeholder, K, obj2cam, light=light, spp=spp, max_texture_size=None)
        self._mi, self._dr = mi, dr
        self.scene = mi.load_dict(scene_dict)
        self.params = mi.traverse(self.scene)
        self.key = texture_param_key(self.params)
        self.params.keep([self.key])
        self.spp = int(spp)
        self.mode: GradMode = mode
        self.texture_shape = (h, w)
        self.image_shape = (K.height, K.width)

        params, key, scene, spp_ = self.params, self.key, self.scene, self.spp
        integ, sensor = self.scene.integrator(), self.scene.sensors()[0]

        @dr.wrap(source="torch", target="drjit")
        def _unbiased(tex_lin, seed: int, seed_grad: int):
            params[key] = tex_lin
            params.update()
            return mi.render(scene, params, spp=spp_, seed=seed, seed_grad=seed_grad)

        @dr.wrap(source="torch", target="drjit")
        def _replay(tex_lin, seed: int):
            params[key] = tex_lin
            params.update()
            return integ.render(scene, sensor, seed=seed, spp=spp_, develop=True, evaluate=False)

        self._unbiased, self._replay = _unbiased, _replay

    def __call__(self, texture_linear: Tensor, seed: int = 0) -> Tensor:
        if texture_linear.shape != (*self.texture_shape, 3):
            raise ValueError(f"texture_linear must be {(*self.texture_shape, 3)}, got {tuple(texture_linear.shape)}")
        x = texture_linear.to(torch.float32).cpu().contiguous()
        seed = int(seed) % (2**31)
        match self.mode:
            case "unbiased":
                # Any seed_grad != seed decorrelates the two passes; seed + 2^31 never collides with seed.
                out = self._unbiased(x, seed, seed + 2**31)
            case "replay":
                out = self._replay(x, seed)
            case _:
                assert_never(self.mode)
        return out.to(texture_linear.device)


def composite_srgb(rgba_linear: Tensor, background: Tensor) -> Tensor:
    """Premultiplied linear RGBA (H, W, 4) over an sRGB background (H, W, 3) -> sRGB composite (H, W, 3).

    The object's straight colour ``rgb / alpha`` is clipped to [0, 1], sRGB-encoded and blended with alpha,
    as :func:`codesign.crosscheck.mitsuba.render` does; differentiable w.r.t. the RGB.
    """
    if rgba_linear.shape[-1] != 4 or background.shape != rgba_linear.shape[:-1] + (3,):
        raise ValueError(f"rgba_linear (H, W, 4) and background (H, W, 3) must match, got {tuple(rgba_linear.shape)} and {tuple(background.shape)}")
    alpha = rgba_linear[..., 3:].clamp(0.0, 1.0).detach()
    covered = alpha > 0.0
    # The clamp only keeps the untaken branch of the where finite (alpha = 0 there).
    straight = torch.where(covered, rgba_linear[..., :3] / alpha.clamp_min(1e-8), torch.zeros_like(rgba_linear[..., :3]))
    srgb = linear_to_srgb(straight.clamp(0.0, 1.0))
    return srgb * alpha + background.to(srgb) * (1.0 - alpha)


def upsample_delta(delta: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear upsampling (align_corners=False) of a (h, w, 3) change to (H, W, 3)."""
    if tuple(delta.shape[:2]) == tuple(size):
        return delta
    x = delta.permute(2, 0, 1)[None]
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)[0].permute(1, 2, 0)


@dataclass(frozen=True)
class TextureSchedule:
    """:func:`optimize_texture`'s optimiser, renders and parametrisation."""

    steps: int = 50
    """Adam iterations."""
    lr: float = 0.02
    """Adam's learning rate (sRGB units per step)."""
    spp: int = 8
    """Samples per pixel per render (each step uses fresh seeds)."""
    delta_scale: int = 8
    """The change lives at ``1/delta_scale`` of the optimised texture's resolution."""
    seed: int = 0
    """Base seed of the Monte Carlo renders (and of the frame, pose and colour draws)."""
    callback: Callable[[dict], None] | None = None
    """Called with each step's (read-only) history record."""


@dataclass(frozen=True)
class TexturePenalty:
    """What :func:`optimize_texture` adds to the task loss for the size of the change."""

    budget_lambda: float = 1.0
    """Weight of ``mean(up(delta)^2)``."""
    delta_e_lambda: float = 0.0
    """Weight of the mean CIEDE2000 between the texture before and after."""
    budget: Callable[[Any], dict] | None = None
    """The NeRF backend's budget instead of the two weights (a :class:`codesign.optim.constraints.Budget`, e.g.
    ``codesign.pipeline.make_budget(scene)``): it gets ``BudgetInputs(delta = the composites' change on object
    pixels (N, 3), before, after (B, H, W, 3), mask)``, where ``before`` is the unchanged texture rendered with
    the same seed (common random numbers, so render noise is not counted as change)."""


@dataclass(frozen=True)
class TextureEOT:
    """:func:`optimize_texture`'s expectation over transformations (the NeRF backend's, by default none)."""

    batch_frames: int = 0
    """Render this many randomly drawn (frame, pose variant) pairs per step (0: all of them)."""
    photometric: Callable[[Tensor, torch.Generator], Tensor] | None = None
    """Colour jitter of the composites, ``photometric(x (B, 3, H, W), generator)`` (e.g.
    :class:`codesign.optim.problem.PhotometricJitter`), drawn from a generator seeded by ``seed``."""
    pose_variants: int = 1
    """Renders per frame: the frame itself and ``pose_variants - 1`` copies with a random object-pose jitter (the
    target is then the render's alpha > 0.5), the expectation over poses the NeRF backend's cache uses."""
    pose_jitter_deg: float = 0.0
    """Rotation jitter of the pose variants (degrees)."""
    pose_jitter_m: float = 0.0
    """Translation jitter of the pose variants (metres)."""


def optimize_texture(
    mesh: trimesh.Trimesh,
    texture: Image.Image | np.ndarray | Tensor | None,
    frames: Sequence[Frame],
    estimator: Callable[[Tensor], Tensor],
    loss_fn: Callable[[Tensor, Tensor], Tensor],
    schedule: TextureSchedule = TextureSchedule(),
    *,
    penalty: TexturePenalty = TexturePenalty(),
    eot: TextureEOT = TextureEOT(),
) -> tuple[Tensor, list[dict]]:
    """Adam on a smooth texture change, rendered by Mitsuba (``direct`` integrator, the training light), so that
    ``estimator`` succeeds on ``frames``.

    Args:
        mesh: UV-mapped mesh; ``texture`` None takes the mesh's own image.
        texture: sRGB texture (any form :func:`~codesign.crosscheck.mitsuba.texture_array` takes), optimised at
            most at 512 px an edge; the returned texture has the input's full resolution.
        frames: scene frames (background, K, obj2cam, GT mask); every step renders all of them.
        estimator: frozen torch callable, (B, 3, H, W) sRGB in [0, 1] -> (B, H, W) probability.
        loss_fn: ``loss_fn(prob (B, H, W), mask (B, H, W)) -> scalar`` task loss (lower is better).
        schedule, penalty, eot: see :class:`TextureSchedule`, :class:`TexturePenalty`, :class:`TextureEOT`.

    Returns:
        ``(texture_after (H, W, 3) float32 sRGB at the input's resolution, history)``, one history dict per step
        with ``step``, ``loss``, ``task``, ``budget``, ``delta_e``, ``delta_rms``, ``iou`` (prob > 0.5 vs masks).
    """
    _require_ad()
    steps, delta_scale, seed, pose_variants = schedule.steps, schedule.delta_scale, schedule.seed, eot.pose_variants
    if steps < 0:
        raise ValueError(f"steps={steps} must be >= 0")
    if len(frames) == 0:
        raise ValueError("frames is empty: optimize_texture needs at least one scene frame")
    if delta_scale < 1:
        raise ValueError(f"delta_scale={delta_scale} must be >= 1")
    source = mesh_texture(mesh) if texture is None else texture
    full = torch.from_numpy(texture_array(source))
    base = torch.from_numpy(texture_array(source, max_size=512))  # small renders cannot resolve more
    H, W = base.shape[:2]
    delta = torch.zeros((max(1, -(-H // delta_scale)), max(1, -(-W // delta_scale)), 3), requires_grad=True)
    if pose_variants < 1 or eot.batch_frames < 0:
        raise ValueError(f"pose_variants={pose_variants} must be >= 1 and batch_frames={eot.batch_frames} >= 0")
    if any(tuple(f.mask.shape) != (f.K.height, f.K.width) or tuple(f.background.shape) != (f.K.height, f.K.width, 3) for f in frames):
        raise ValueError("every frame's mask (H, W) and background (H, W, 3) must match its K.height x K.width")
    if len({tuple(f.mask.shape) for f in frames}) != 1:
        raise ValueError("optimize_texture batches the frames: they must all have the same image size")
    from codesign.optim.constraints import BudgetInputs
    from codesign.optim.problem import jitter_pose

    gen = torch.Generator().manual_seed(int(seed))
    renderers, backgrounds, targets = [], [], []
    for f in frames:
        for v in range(pose_variants):
            pose = f.obj2cam if v == 0 else jitter_pose(f.obj2cam.to(torch.float64), eot.pose_jitter_deg,
                                                        eot.pose_jitter_m, gen)
            r = DifferentiableRender(mesh, f.K, pose, texture_shape=(H, W), spp=schedule.spp)
            if v == 0:
                target = (f.mask.to(torch.float32) > 0.5).to(torch.float32)
            else:  # the jittered pose's silhouette: the render's coverage
                with torch.no_grad():
                    target = (r(srgb_to_linear(base), seed=0)[..., 3] > 0.5).to(torch.float32)
            renderers.append(r)
            backgrounds.append(f.background.to(torch.float32))
            targets.append(target)
    n_views = len(renderers)
    k = n_views if eot.batch_frames == 0 else min(eot.batch_frames, n_views)
    lin_base = srgb_to_linear(base)
    optim = torch.optim.Adam([delta], lr=schedule.lr)
    history: list[dict] = []
    for step in range(steps):
        optim.zero_grad(set_to_none=True)
        pick = list(range(n_views)) if k == n_views else torch.randperm(n_views, generator=gen)[:k].tolist()
        seeds = [seed * 1_000_003 + step * n_views + i for i in pick]
        masks = torch.stack([targets[i] for i in pick])
        befores = None
        if penalty.budget is not None:
            # Before the differentiable renders: Mitsuba's backward pass reads the scene's texture parameter
            # as it is at backward time, so it must hold the changed (grad-enabled) texture last.
            with torch.no_grad():
                befores = torch.stack([composite_srgb(renderers[i](lin_base, seed=sd), backgrounds[i]) for i, sd in zip(pick, seeds)])
        up = upsample_delta(delta, (H, W))
        tex = (base + up).clamp(0.0, 1.0)
        lin = srgb_to_linear(tex)
        comps = torch.stack([composite_srgb(renderers[i](lin, seed=sd), backgrounds[i]) for i, sd in zip(pick, seeds)])
        x = comps.permute(0, 3, 1, 2)
        if eot.photometric is not None:
            x = eot.photometric(x, gen)
        prob = estimator(x)
        if prob.shape != masks.shape:
            raise ValueError(f"estimator must return (B, H, W) probabilities {tuple(masks.shape)}, got {tuple(prob.shape)}")
        task = loss_fn(prob, masks)
        if befores is not None:
            sel = masks > 0.5
            terms = penalty.budget(BudgetInputs(delta=(comps - befores)[sel], before=befores, after=comps, mask=masks))
            size = terms["total"]
            de = terms.get("delta_e", torch.zeros(()))
            loss = task + size
            budget_value = size
        else:
            budget_value = up.square().mean()
            de = delta_e2000_rgb(base, tex).mean() if penalty.delta_e_lambda > 0 else torch.zeros(())
            loss = task + penalty.budget_lambda * budget_value + penalty.delta_e_lambda * de
        if not torch.isfinite(loss):
            raise FloatingPointError(f"texture optimisation: loss is {float(loss)} at step {step}")
        loss.backward()
        optim.step()
        with torch.no_grad():
            ious = [mask_iou(p, m) for p, m in zip(prob, masks)]
        record = {
            "step": step,
            "loss": float(loss.detach()),
            "task": float(task.detach()),
            "budget": float(budget_value.detach()),
            "delta_e": float(de.detach()),
            "delta_rms": float(up.detach().square().mean().sqrt()),
            "iou": float(np.mean(ious)),
        }
        history.append(record)
        if schedule.callback is not None:
            schedule.callback(dict(record))
    with torch.no_grad():
        after = (full + upsample_delta(delta.detach(), tuple(full.shape[:2]))).clamp(0.0, 1.0)
    return after.to(torch.float32), history
