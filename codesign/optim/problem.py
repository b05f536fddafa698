"""One co-design step as a composed objective: sample → render (cached or full) → jitter → estimator → loss.

:class:`CodesignObjective` is the callable the loop (:func:`codesign.optim.loop.codesign_loop`) minimises:

    loss = task_loss(estimator(jitter(composite(base + Δ))), target) + Σ budget terms        (seed 001, eq. 1)

Two render paths:

* **cached** (colour mode): every optimisation frame, and ``jitter_variants - 1`` copies of it with a small
  random object-pose jitter, is rendered once with the frozen base field (:class:`~codesign.render.cache.FrameCache`);
  each step evaluates only the perturbation at the kept samples. The expectation over poses is over that fixed
  set of cached variants.
* **full** (density modes, or ``use_cache=False``): each step renders the sampled frames with
  :class:`~codesign.fields.perturbation.PerturbedField`, with fresh pose jitter, optionally only
  ``rays_per_step`` random rays inside the mask (seed 001's N = 12000), the rest from the last full render.

The target of the task loss is the object's silhouette at the frame's pose: the GT mask for unjittered frames,
the base render's opacity > 0.5 for jittered ones. Held-out frames never enter here.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from typing import Any, Callable, Literal, Protocol, Sequence, runtime_checkable

import torch
from torch import Tensor, nn

from codesign.data.types import Frame, check_no_heldout
from codesign.fields.perturbation import PerturbedField
from codesign.geometry.lie import se3_exp
from codesign.optim.constraints import Budget, BudgetInputs
from codesign.optim.eot import LightJitter, Photometric, check_finite_image, photometric_jitter, relight_object
from codesign.render.cache import FrameCache
from codesign.render.composite import FrameRender, PixelBox, render_frame

__all__ = ["CodesignObjective", "ObjectiveFrames", "ObjectiveRender", "EOTSettings", "PhotometricJitter", "Predictor",
           "jitter_pose", "crop_to_masks"]

_WEIGHT_EPS = 1e-3  # cache: drop samples of lower weight (max colour error 0.3/255, 10x faster; bench_codesign.py)
_MIN_BOX_PX = 4.0  # detection: frames whose target box is smaller are skipped


@runtime_checkable
class Predictor(Protocol):
    """An estimator as the objective reads it: ``predict(images (B, 3, H, W))`` gives its
    :class:`~codesign.adapters.preprocessing.TaskOutput` (an :class:`~codesign.adapters.base.Estimator`, or any
    object with that method)."""

    def predict(self, images: Tensor, out_size: tuple[int, int] | None = None) -> Any: ...


def crop_to_masks(before: Tensor, after: Tensor, mask: Tensor, boxes: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Each image (B, H, W, 3) cut to its mask's bounding box, zero-padded (mask 0) to the largest box.

    The budget's per-pixel terms are masked means over the object's pixels, so they are unchanged (exactly), and
    they cost what the object's pixels cost, not the frame's (measured: the ΔE2000 term over whole 640x480
    frames took 75 % of a step; benchmarks/bench_resolution.py). ``boxes`` (B, 4): the masks' boxes where the
    caller has them (:func:`~codesign.objectives.boxes_from_masks` of ``mask``), else they are found here.
    """
    from codesign.objectives import boxes_from_masks

    if boxes is None:
        boxes, valid = boxes_from_masks(mask)
    else:
        valid = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    if not bool(valid.all()):
        return before, after, mask
    bx = boxes.long().tolist()
    hmax = max(y2 - y1 for _, y1, _, y2 in bx)
    wmax = max(x2 - x1 for x1, _, x2, _ in bx)
    if hmax * wmax * 2 > mask.shape[1] * mask.shape[2]:
        return before, after, mask  # boxes cover most of the frame: cropping saves little
    outs = [_pad_stack([t[i, y1:y2, x1:x2] for i, (x1, y1, x2, y2) in enumerate(bx)], hmax, wmax)
            for t in (before, after, mask)]
    return outs[0], outs[1], outs[2]


def _pad_stack(crops: list[Tensor], hmax: int, wmax: int) -> Tensor:
    out = []
    for c in crops:
        pad = (0, 0, 0, wmax - c.shape[1], 0, hmax - c.shape[0]) if c.ndim == 3 else (0, wmax - c.shape[1], 0, hmax - c.shape[0])
        out.append(torch.nn.functional.pad(c, pad))
    return torch.stack(out)


def _budget_crops(variants: Sequence["_Variant"], patches: Sequence[Tensor | None]) -> tuple[Tensor, Tensor, Tensor] | None:
    """:func:`crop_to_masks` read from each render's box patch (no frame-sized tensor takes a gradient), or
    None where a variant has no patch or its object box is not inside the rendered box."""
    cuts = []
    for var, patch in zip(variants, patches):
        if patch is None or var.cache is None:
            return None
        x1, y1, x2, y2 = (int(v) for v in var.object_box.tolist())
        b = var.cache.box
        if x2 <= x1 or y2 <= y1 or x1 < b.u0 or y1 < b.v0 or x2 > b.u1 or y2 > b.v1:
            return None
        cuts.append((var.before[y1:y2, x1:x2], patch[y1 - b.v0 : y2 - b.v0, x1 - b.u0 : x2 - b.u0],
                     var.silhouette[y1:y2, x1:x2]))
    hmax, wmax = max(c[0].shape[0] for c in cuts), max(c[0].shape[1] for c in cuts)
    return tuple(_pad_stack([c[k] for c in cuts], hmax, wmax) for k in range(3))  # type: ignore[return-value]


def jitter_pose(obj2cam: Tensor, rot_deg: float, trans_m: float, generator: torch.Generator) -> Tensor:
    """``obj2cam`` composed with a random small rigid motion of the object about its own origin.

    The rotation vector and translation are Gaussian with standard deviations ``rot_deg`` (degrees) and
    ``trans_m`` (metres) per axis.
    """
    xi = torch.randn(6, generator=generator, dtype=torch.float64)
    xi[:3] *= trans_m
    xi[3:] *= math.radians(rot_deg)
    return obj2cam @ se3_exp(xi).to(obj2cam.dtype)


@dataclass(frozen=True)
class PhotometricJitter:
    """Ranges of the colour jitter of composites (see :mod:`codesign.optim.eot` for the model).

    Each image of a step gets its own :class:`~codesign.optim.eot.Photometric` drawn from the step's generator
    (so a resumed run draws the same jitter): brightness offset in ``±brightness``, contrast ``1 ± contrast``,
    per-channel white-balance gains ``1 ± white_balance``, Gaussian noise of std ``noise_std``.
    """

    brightness: float = 0.0
    contrast: float = 0.0
    white_balance: float = 0.0
    noise_std: float = 0.0

    @property
    def active(self) -> bool:
        return any(v > 0 for v in (self.brightness, self.contrast, self.white_balance, self.noise_std))

    def draw(self, generator: torch.Generator) -> Photometric:
        u = lambda n=1: (torch.rand(n, generator=generator, dtype=torch.float64) * 2.0 - 1.0)  # noqa: E731
        gains = tuple(float(1.0 + self.white_balance * g) for g in u(3))
        return Photometric(gains, 1.0 + self.contrast * float(u()), self.brightness * float(u()), self.noise_std,
                           int(torch.randint(2**31 - 1, (1,), generator=generator)))

    def __call__(self, x: Tensor, generator: torch.Generator) -> Tensor:
        """Jitter a batch (B, 3, H, W); identity when no range is set."""
        if not self.active:
            return check_finite_image(x, "composite")
        return torch.stack([photometric_jitter(img, self.draw(generator), channel_dim=0) for img in x])


@dataclass(frozen=True)
class ObjectiveFrames:
    """The frames :class:`CodesignObjective` optimises on, checked against the held-out ones when made."""

    train: Sequence[Frame]
    """The optimisation frames (at least one; never a held-out one)."""
    heldout: Sequence[Frame] = ()
    """The held-out frames, only to refuse them if they appear among ``train`` (by identity or by name)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "train", tuple(self.train))
        object.__setattr__(self, "heldout", tuple(self.heldout))
        if not self.train:
            raise ValueError("co-design needs at least one optimisation frame")
        check_no_heldout(self.train, self.heldout)


@dataclass(frozen=True)
class ObjectiveRender:
    """How :class:`CodesignObjective` renders a step's composites and which part of them the estimator reads."""

    aabb: Tensor
    """The object's box (2, 3)."""
    renderer_kwargs: dict[str, Any]
    """Keywords of the ray renderer (``n_samples``, ``occupancy``, ...)."""
    composite: Literal["opacity", "mask"] = "opacity"
    """How the object is put over the background photo (seed 001's two ways)."""
    use_cache: bool = True
    """Cached frozen geometry (colour mode only; module doc)."""
    rays_per_step: int = 0
    """Full path only: random rays inside the mask per frame (0: the whole box)."""
    crop_scale: float = 0.0
    """> 0: the estimator reads a square crop of this many times the object's box (fully convolutional cards); with
    the cache each variant is cut once to a window around it, else :func:`~codesign.adapters.crop.predict_on_crops`."""


@dataclass(frozen=True)
class EOTSettings:
    """The expectation over transformations of :class:`CodesignObjective` (no jitter by default)."""

    batch_frames: int = 4
    """Variants (frames and their pose-jittered copies) per step."""
    jitter_variants: int = 3
    """Cached path: variants per frame (the frame itself included), each other one at a jittered object pose."""
    pose_jitter_deg: float = 0.0
    """Object-pose jitter: rotation std per axis (degrees), see :func:`jitter_pose`."""
    pose_jitter_m: float = 0.0
    """Translation std per axis (metres)."""
    photometric: PhotometricJitter = PhotometricJitter()
    """Colour jitter of the composites."""
    lighting: LightJitter = LightJitter()
    """Relights the object's pixels with normals from the base density's gradient (cached path only)."""
    seed: int = 0
    """Seeds the cached variants' pose jitter."""
    target_fn: Callable[[Frame], Tensor] | None = None
    """``frame -> (H, W)`` target region at a frame's pose (without it, frames with a ``target`` get no jittered copies)."""


@dataclass
class _Variant:
    frame: Frame
    target: Tensor  # (H, W) silhouette the estimator should find
    before: Tensor  # (H, W, 3) composite with the unperturbed object
    cache: FrameCache | None = None
    last_full: FrameRender | None = None
    normals: Tensor | None = None  # (h, w, 3) camera-space normals in the cache's box (lighting EOT only)
    object_box: Tensor | None = None  # (4,) xyxy box of the object's silhouette (estimators that crop around it)
    silhouette: Tensor | None = None  # (H, W) the object's pixels: where the budget measures the change
    window: PixelBox | None = None  # crop_scale: the frame's pixels this variant keeps (its tensors are cut to it)
    before_net: Tensor | None = None  # (3, h, w) ``before`` at the network's input size (frames larger than it)
    target_net: Tensor | None = None  # (h, w) the target at that size (segmentation)


class CodesignObjective:
    """``(step, generator) -> (loss, terms)`` for :func:`~codesign.optim.loop.codesign_loop` (module doc).

    Args:
        perturbation: the :class:`~codesign.fields.perturbation.PerturbationField` being optimised.
        base: the frozen base field callable.
        frames: the optimisation frames, checked against the held-out ones (:class:`ObjectiveFrames`).
        estimator: frozen estimator: images (B, 3, H, W) → its :class:`~codesign.adapters.preprocessing.TaskOutput`
            through ``estimator.predict`` (a plain callable returning (B, H, W) probabilities works too).
        task_loss: ``(output, target (B, H, W)) -> scalar``: ``output`` is what the estimator gives (the
            TaskOutput, whose log-probabilities keep a gradient where the model is confidently wrong).
        budget: :class:`~codesign.optim.constraints.Budget` of named terms.
        render, eot: see :class:`ObjectiveRender`, :class:`EOTSettings`.
    """

    def __init__(
        self,
        *,
        perturbation: nn.Module,
        base: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]],
        frames: ObjectiveFrames,
        estimator: Predictor | Callable[[Tensor], Tensor],
        task_loss: Callable[[Tensor, Tensor], Tensor],
        budget: Budget,
        render: ObjectiveRender,
        eot: EOTSettings = EOTSettings(),
    ) -> None:
        if not isinstance(frames, ObjectiveFrames):
            raise TypeError(f"CodesignObjective: frames must be an ObjectiveFrames, got {type(frames).__name__}")
        use_cache = render.use_cache and getattr(perturbation, "mode", "colour") == "colour"  # else it goes stale
        self.perturbation, self.base, self.estimator = perturbation, base, estimator
        self.task_loss, self.budget, self.render, self.eot, self.use_cache = task_loss, budget, render, eot, use_cache
        self.aabb, self.rkw, self.composite = render.aabb, dict(render.renderer_kwargs), render.composite
        self.pose_jitter, self.crop_scale = (eot.pose_jitter_deg, eot.pose_jitter_m), float(render.crop_scale)
        if self.crop_scale > 0 and getattr(getattr(estimator, "card", None), "input", None) is not None \
                and estimator.card.input.multiple_of is None:
            raise ValueError(f"optimize.crop_scale = {self.crop_scale:g} needs a fully convolutional estimator card "
                             f"([input] multiple_of); {estimator.card.label} has a fixed input size")
        self.task = getattr(estimator, "task", "segmentation")
        self.skipped_small: list[str] = []
        self.perturbed = PerturbedField(base, perturbation)
        gen = torch.Generator().manual_seed(eot.seed)
        n_var = max(1, eot.jitter_variants) if use_cache and any(j > 0 for j in self.pose_jitter) else 1
        self.variants: list[_Variant] = []
        for frame in frames.train:
            for v in range(n_var):
                f = frame if v == 0 else replace(frame, obj2cam=jitter_pose(frame.obj2cam, *self.pose_jitter, gen),
                                                 name=f"{frame.name}~{v}")
                var = self._prepare(f, jittered=v > 0)
                if var is not None:
                    self.variants.append(var)
        if self.skipped_small:
            warnings.warn(f"{len(self.skipped_small)} optimisation frame(s) skipped: the object's box is under "
                          f"{_MIN_BOX_PX:g} px ({', '.join(self.skipped_small[:3])}{' ...' if len(self.skipped_small) > 3 else ''})",
                          stacklevel=2)
        if not self.variants:
            raise ValueError(
                "every optimisation frame is empty or too small (the object projects outside the image, the mask has "
                f"zero area, or the detector's target box is under {_MIN_BOX_PX:g} px); check the frames' obj2cam poses "
                "and masks"
            )
        self.window = self._window_side() if self.crop_scale > 0 and self.use_cache else 0
        if self.window:
            self.variants = [self._to_window(v, self.window) for v in self.variants]
        self.resize_ops = None if self.window else self._network_resize()

    @torch.no_grad()
    def _prepare(self, frame: Frame, jittered: bool) -> _Variant | None:
        if self.use_cache:
            cache = FrameCache.build(self.base, frame, aabb=self.aabb, renderer_kwargs=self.rkw,
                                     weight_eps=_WEIGHT_EPS, mode=self.composite)
            if cache.empty:
                return None
            base = cache.render(lambda x: torch.zeros_like(x))
            before, opacity, box = base.image, base.opacity, base.box
        else:
            fr = render_frame(self.base, frame, aabb=self.aabb, renderer_kwargs=self.rkw, mode=self.composite)
            if fr.empty:
                return None
            cache, before, opacity, box = None, fr.image, fr.opacity, fr.box
        if frame.target is not None and (not jittered or self.eot.target_fn is not None):
            # A texture region (a logo, the label's text): at a jittered pose it is projected anew.
            t = self.eot.target_fn(frame) if jittered else frame.target
            target = (t > 0.5).to(before.dtype)
        elif frame.target is not None:
            return None  # a jittered pose whose region cannot be projected: keep only the frame itself
        elif jittered or frame.mask is None:
            target = torch.zeros(before.shape[:2], dtype=before.dtype)
            target[box.slices] = (opacity > 0.5).to(before.dtype)
        else:
            target = (frame.mask > 0.5).to(before.dtype)
        if float(target.sum()) <= 0:
            return None
        from codesign.objectives import boxes_from_masks

        if self.task == "detection":
            _, ok = boxes_from_masks(target[None], min_size=_MIN_BOX_PX)
            if not bool(ok[0]):
                self.skipped_small.append(frame.name or "?")
                return None
        normals = self._normals(cache, frame) if cache is not None and self.eot.lighting.active else None
        if jittered or frame.mask is None:
            sil = torch.zeros(before.shape[:2], dtype=before.dtype)
            sil[box.slices] = (opacity > 0.5).to(before.dtype)
        else:
            sil = frame.mask
        sil = (sil > 0.5).to(before.dtype)
        object_box = boxes_from_masks(sil[None])[0][0]
        return _Variant(frame, target, before, cache, normals=normals, object_box=object_box, silhouette=sil)

    def _window_side(self) -> int:
        """The side (px) of the square window every variant is cut to when the estimator reads a crop
        (``crop_scale``): ``crop_scale`` x the largest object box, rounded up to the card's ``multiple_of``; 0
        when it does not fit in a frame."""
        card = getattr(self.estimator, "card", None)
        m = getattr(getattr(card, "input", None), "multiple_of", None)
        if m is None or getattr(self.estimator, "crops", False):
            return 0
        need = max(max(x2 - x1, y2 - y1) for x1, y1, x2, y2 in (v.object_box.tolist() for v in self.variants))
        side = int(math.ceil(need * self.crop_scale / m)) * m
        h, w = self.variants[0].before.shape[:2]
        return side if side <= min(h, w) and all(v.before.shape[:2] == (h, w) for v in self.variants) else 0

    def _to_window(self, var: _Variant, side: int) -> _Variant:
        """``var`` cut to a ``side`` x ``side`` window around its object (shifted to stay inside the frame): the
        step then composites, jitters and reads only those pixels, at the frame's scale, and costs the object's
        neighbourhood whatever the frame's size."""
        h, w = var.before.shape[:2]
        x1, y1, x2, y2 = var.object_box.tolist()
        u0 = min(max(int(round((x1 + x2) / 2 - side / 2)), 0), w - side)
        v0 = min(max(int(round((y1 + y2) / 2 - side / 2)), 0), h - side)
        win = PixelBox(u0, v0, u0 + side, v0 + side)
        rows, cols = win.slices
        b, cache = var.cache.box, var.cache.cropped(win)
        normals = var.normals
        if normals is not None:  # (h, w, 3) over the rendered box: keep the part inside the window
            nb = cache.box
            normals = normals[nb.v0 + v0 - b.v0 : nb.v1 + v0 - b.v0, nb.u0 + u0 - b.u0 : nb.u1 + u0 - b.u0]
        shift = torch.tensor([u0, v0, u0, v0], dtype=var.object_box.dtype)
        return replace(var, target=var.target[rows, cols], before=var.before[rows, cols], cache=cache,
                       normals=normals, silhouette=var.silhouette[rows, cols], object_box=var.object_box - shift,
                       window=win)

    def _network_resize(self) -> tuple[Tensor, Tensor] | None:
        """(Ry (h, H), Rx (w, W)): the card's resize of a whole frame (H, W) to the network's input (h, w) as two
        matrices, ``resize(img) = Ry @ img @ Rx^T`` per channel (the antialiased bilinear resize is separable;
        read off by resizing identity matrices), or None where frames are already at the network's size.

        A step changes only the rendered box, so its network input is ``resize(before)`` (made once per
        variant) plus ``Ry[:, box rows] @ (after − before)[box] @ Rx[:, box cols]^T``: exact, and it costs the
        box, not the frame. The segmentation loss is then taken at the network's output size, against the
        target resized once per variant (area, > 0.5), not on maps upsampled to the frame.
        """
        est = self.estimator
        if not (hasattr(est, "network_input") and hasattr(est, "predict")) or getattr(est, "crops", False) \
                or self.crop_scale > 0 or not self.use_cache or getattr(est, "card", None) is None:
            return None
        h, w = self.variants[0].before.shape[:2]
        if any(v.before.shape[:2] != (h, w) for v in self.variants):
            return None
        from codesign.adapters.preprocessing import network_size, resize_images

        nh, nw = network_size(est.card.input, h, w)
        if (nh, nw) == (h, w):
            return None
        dt = self.variants[0].before.dtype
        # (A side of 1 takes another kernel path in torch's antialiased resize: give the other side 2 pixels.)
        ry = resize_images(torch.eye(h, dtype=dt)[None, :, :, None].expand(1, h, h, 2), (nh, 2))[0, :, :, 0].T.contiguous()
        rx = resize_images(torch.eye(w, dtype=dt)[None, :, None, :].expand(1, w, 2, w), (2, nw))[0, :, 0, :].T.contiguous()
        for v in self.variants:
            v.before_net = resize_images(v.before.permute(2, 0, 1)[None], (nh, nw))[0]
            if self.task == "segmentation":
                area = torch.nn.functional.interpolate(v.target[None, None], size=(nh, nw), mode="area")[0, 0]
                v.target_net = (area > 0.5).to(v.target.dtype)
        return ry, rx

    def _network_images(self, variants: list[_Variant], patches: list[Tensor]) -> Tensor:
        """(B, 3, h, w) the network's input of each composite: ``resize(before) + resize(after − before)``, the
        second over the rendered box only (:meth:`_network_resize`); ``patches``: the composites inside it."""
        ry, rx = self.resize_ops
        out = []
        for var, patch in zip(variants, patches):
            rows, cols = var.cache.box.slices
            d = (patch - var.before[rows, cols]).to(ry.dtype)  # (bh, bw, 3)
            out.append(var.before_net + torch.einsum("iy,yxc,jx->cij", ry[:, rows], d, rx[:, cols]))
        return torch.stack(out)

    def _normals(self, cache: FrameCache, frame: Frame) -> Tensor:
        """(h, w, 3) camera-space unit normals in the cache's box: minus the base density's gradient at the kept
        samples, weighted by their compositing weights (0 where the ray kept nothing)."""
        with torch.enable_grad():
            x = cache.points.detach().clone().requires_grad_(True)
            d = torch.zeros_like(x)
            d[:, 2] = 1.0
            sigma = self.base(x, d)[0]
            (g,) = torch.autograd.grad(sigma.sum(), x)
        # Unnormalised: samples where the density is flat (deep inside, or empty space) carry little direction.
        n = -g
        pix = torch.zeros(cache.opacity.shape[0], 3, dtype=n.dtype, device=n.device).index_add_(0, cache.ray, cache.weights[:, None] * n)
        pix = pix @ frame.obj2cam[:3, :3].to(pix).T
        pix = pix / pix.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return pix.reshape(cache.box.height, cache.box.width, 3).detach()

    def _render(self, var: _Variant, gen: torch.Generator) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor | None]:
        """(image (H, W, 3), the composite inside the cache's box (h, w, 3) or None, Δ at samples or None, their
        weights or None). Steps that only need the box read the patch: the frame-sized image then takes no
        gradient (a frame-sized zero gradient per image was a third of a 640x480 step)."""
        if var.cache is not None:
            out = var.cache.render(self.perturbation.delta_rgb)
            image, patch = out.image, out.patch
            if var.normals is not None:
                image = relight_object(image, out.rgb, out.opacity, var.normals, out.box.slices, self.eot.lighting.draw(gen))
                patch = image[out.box.slices]
            return image, patch, out.delta, out.weights
        frame = var.frame
        if any(j > 0 for j in self.pose_jitter):
            frame = replace(frame, obj2cam=jitter_pose(frame.obj2cam, *self.pose_jitter, gen))
        subset = self.render.rays_per_step or None
        if subset is not None and var.last_full is None:
            with torch.no_grad():
                var.last_full = render_frame(self.perturbed, frame, aabb=self.aabb, renderer_kwargs=self.rkw,
                                             mode=self.composite)
        fr = render_frame(self.perturbed, frame, aabb=self.aabb, renderer_kwargs=self.rkw, rays_subset=subset,
                          last_full=var.last_full, mode=self.composite, generator=gen)
        if fr.empty:
            return var.before, None, None, None
        return fr.image, None, None, None

    def __call__(self, step: int, generator: torch.Generator) -> tuple[Tensor, dict[str, float]]:
        n = len(self.variants)
        k = min(self.eot.batch_frames, n)
        pick = torch.randperm(n, generator=generator)[:k].tolist()
        images, patches, befores, targets, deltas, weights, obj_boxes, sils = [], [], [], [], [], [], [], []
        for i in pick:
            var = self.variants[i]
            obj_boxes.append(var.object_box)
            sils.append(var.silhouette)
            img, patch, delta, w = self._render(var, generator)
            images.append(img)
            patches.append(patch)
            befores.append(var.before)
            targets.append(var.target)
            if delta is not None:
                deltas.append(delta)
                weights.append(w)
        predict = getattr(self.estimator, "predict", None)
        picked = [self.variants[i] for i in pick]
        resized = predict is not None and hasattr(self.estimator, "network_input") and self.resize_ops is not None
        # Frame-sized stacks only where a step reads whole frames (not when it reads the boxes, _network_resize).
        after = None if resized else torch.stack(images)  # (B, H, W, 3)
        seg_at_net = resized and self.task == "segmentation"
        target = torch.stack([v.target_net for v in picked]) if seg_at_net else torch.stack(targets)
        if predict is not None and hasattr(self.estimator, "network_input"):
            # Resize to the network's input first: the jitter (per-image colour, exact under resizing; its
            # noise is then drawn at the network's resolution, the pixels the model reads) costs the network's
            # pixels, not the frame's. Identity when the frames are already at the network's size.
            hw = tuple(images[0].shape[:2])
            if resized:  # frames larger than the network's input (_network_resize)
                x = self.eot.photometric(self._network_images(picked, patches), generator)
                # segmentation: the loss at the network's output size
                out = predict(x) if seg_at_net else predict(x, out_size=hw)
            else:
                x = self.eot.photometric(self.estimator.network_input(after.permute(0, 3, 1, 2)), generator)
                if self.crop_scale > 0 and not self.window:  # (windowed variants already are the crop)
                    from codesign.adapters.crop import predict_on_crops

                    out = predict_on_crops(self.estimator, x, torch.stack(obj_boxes), scale=self.crop_scale)
                elif getattr(self.estimator, "crops", False):
                    out = predict(x, boxes=torch.stack(obj_boxes))
                else:
                    out = predict(x, out_size=hw)
        else:
            x = self.eot.photometric(after.permute(0, 3, 1, 2), generator)
            out = predict(x) if predict is not None else self.estimator(x)
        task = self.task_loss(out, target)
        if deltas:
            delta, wts = torch.cat(deltas), torch.cat(weights)
        else:
            pts = self._probe_points(generator)
            delta, wts = self.perturbation.delta_rgb(pts), None
        # The change is measured on the whole object, whatever the estimator is asked to find on it.
        crops = _budget_crops(picked, patches)
        if crops is None:
            crops = crop_to_masks(torch.stack(befores), torch.stack(images), torch.stack(sils), torch.stack(obj_boxes))
        b_crop, a_crop, s_crop = crops
        terms = self.budget(BudgetInputs(delta=delta, weights=wts, before=b_crop, after=a_crop, mask=s_crop,
                                         perturbation=self.perturbation))
        loss = task + terms["total"]
        with torch.no_grad():
            if predict is not None:
                from codesign.metrics import task_scores

                sc = task_scores(out, target)
                train_iou, train_success = float(sc["iou"].mean()), float(sc["success"].mean())
            else:
                from codesign.metrics import iou

                i = iou(out, target)
                train_iou, train_success = float(i.mean()), float((i >= 0.5).float().mean())
        logs = {"task_loss": float(task.detach()), "budget": float(terms["total"].detach()), "train_iou": train_iou,
                "train_success": train_success}
        logs.update({f"budget.{k}": float(v.detach()) for k, v in terms.items() if k != "total"})
        return loss, logs

    def _probe_points(self, generator: torch.Generator, n: int = 4096) -> Tensor:
        """Random points in the AABB where the full path measures ‖Δ‖ (the cache path uses its samples)."""
        lo, hi = self.aabb[0], self.aabb[1]
        return lo + (hi - lo) * torch.rand(n, 3, generator=generator).to(lo)
