"""Put a rendered object into a scene frame: projected box, rays inside it only, composite over the photo.

Only pixels inside the object's projected, dilated AABB are rendered; the rest of the composite is the
background photo itself. Two compositing modes (both from seed 001):

* ``"opacity"``: ``I = C + (1 - α) · B`` with the render's premultiplied colour ``C`` and opacity ``α``
  (the NeRF's own silhouette, "pixels which contain depth information");
* ``"mask"``: ``I = B + Z · (C - α·B)``, i.e. inside the ground-truth mask ``Z`` the render over the photo,
  outside it the photo (where the NeRF's opacity falls short inside Z, the photo shows through).

An empty box (object behind the camera or projecting outside the image) or, in mask mode, a zero-area mask gives
``FrameRender.empty = True`` and the background photo as image; callers skip such frames (the co-design loop
raises if every frame is empty).

Rays per step: ``rays_subset = N`` renders N random pixels inside the mask (seed 001 used N = 12000) with
gradient, and takes every other box pixel from ``last_full`` (a previous full render, no gradient).

Example:
    >>> from codesign.geometry.camera import Intrinsics
    >>> K = Intrinsics(fx=50.0, fy=50.0, cx=32.0, cy=32.0, width=64, height=64)
    >>> T = torch.eye(4); T[2, 3] = -2.0      # object 2 m in front of the camera (OpenGL: -z)
    >>> aabb = torch.tensor([[-0.2, -0.2, -0.2], [0.2, 0.2, 0.2]])
    >>> b = object_box(K, T, aabb, dilate_px=2)
    >>> (b.u0, b.v0, b.u1, b.v1)
    (24, 24, 40, 40)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal

import torch
from jaxtyping import Float
from torch import Tensor
from typing_extensions import assert_never

from codesign.geometry.camera import Intrinsics, invert_pose, pixel_rays, project_points
from codesign.render.renderer import RenderSettings

__all__ = ["PixelBox", "FrameRender", "object_box", "composite_frame", "composite_patch", "render_frame", "box_pixels"]

CompositeMode = Literal["opacity", "mask"]


@dataclass(frozen=True)
class PixelBox:
    """Half-open pixel box ``[u0, u1) x [v0, v1)`` (columns u, rows v) inside the image."""

    u0: int
    v0: int
    u1: int
    v1: int

    @property
    def empty(self) -> bool:
        return self.u1 <= self.u0 or self.v1 <= self.v0

    @property
    def width(self) -> int:
        return max(self.u1 - self.u0, 0)

    @property
    def height(self) -> int:
        return max(self.v1 - self.v0, 0)

    @property
    def area(self) -> int:
        return self.width * self.height

    @property
    def slices(self) -> tuple[slice, slice]:
        """``(rows, cols)`` slices into an (H, W, ...) image."""
        return slice(self.v0, self.v1), slice(self.u0, self.u1)


def object_box(
    K: Intrinsics, obj2cam: Float[Tensor, "4 4"], aabb: Float[Tensor, "2 3"], dilate_px: int = 4
) -> PixelBox:
    """Pixel box of the projected AABB corners, dilated by ``dilate_px`` and clipped to the image.

    Corners behind the camera make the projection unbounded; if some corners are in front the box is then the
    whole image (conservative), if none are the box is empty. An object entirely outside the image gives an
    empty box.
    """
    aabb = torch.as_tensor(aabb, dtype=torch.float64)
    if aabb.shape != (2, 3):
        raise ValueError(f"aabb must be (2, 3) [min, max], got shape {tuple(aabb.shape)}")
    idx = torch.tensor([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)])
    corners = torch.stack([aabb[idx[:, k], k] for k in range(3)], dim=-1)
    uv, depth = project_points(K, obj2cam.detach().to(torch.float64).cpu(), corners, apply_distortion=False)
    front = depth > 1e-9
    if not bool(front.any()):
        return PixelBox(0, 0, 0, 0)
    if not bool(front.all()):
        return PixelBox(0, 0, K.width, K.height)
    lo, hi = uv.min(dim=0).values, uv.max(dim=0).values
    u0 = max(int(math.floor(lo[0].item())) - dilate_px, 0)
    v0 = max(int(math.floor(lo[1].item())) - dilate_px, 0)
    u1 = min(int(math.ceil(hi[0].item())) + dilate_px, K.width)
    v1 = min(int(math.ceil(hi[1].item())) + dilate_px, K.height)
    if u1 <= u0 or v1 <= v0:
        return PixelBox(0, 0, 0, 0)
    return PixelBox(u0, v0, u1, v1)


def box_pixels(box: PixelBox, dtype: torch.dtype = torch.float32, device=None) -> Float[Tensor, "h w 2"]:
    """Pixel centres (h, w, 2) = (u + 0.5, v + 0.5) of the box."""
    u = torch.arange(box.u0, box.u1, dtype=dtype, device=device) + 0.5
    v = torch.arange(box.v0, box.v1, dtype=dtype, device=device) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], dim=-1)


def composite_frame(
    render_out: dict[str, Tensor],
    background: Float[Tensor, "H W 3"],
    box: PixelBox,
    *,
    mode: CompositeMode = "opacity",
    mask: Float[Tensor, "H W"] | None = None,
) -> Float[Tensor, "H W 3"]:
    """Composite a box render (``rgb`` (h, w, 3) premultiplied, ``opacity`` (h, w)) over the photo (H, W, 3).

    Pixels outside ``box`` are the background photo (a copy); gradients flow into the box region only.
    """
    if background.ndim != 3 or background.shape[-1] != 3:
        raise ValueError(f"background must be (H, W, 3), got shape {tuple(background.shape)}")
    if box.empty:
        return background.clone()
    rgb, alpha = render_out["rgb"], render_out["opacity"]
    if rgb.shape != (box.height, box.width, 3) or alpha.shape != (box.height, box.width):
        raise ValueError(
            f"render_out rgb/opacity must be {(box.height, box.width, 3)}/{(box.height, box.width)} for the box, "
            f"got {tuple(rgb.shape)}/{tuple(alpha.shape)}"
        )
    out = background.to(rgb.dtype).clone()
    # Index assignment keeps autograd: out is a fresh tensor and the patch carries the render's graph.
    out[box.slices] = composite_patch(render_out, background, box, mode=mode, mask=mask)
    return out


def composite_patch(
    render_out: dict[str, Tensor],
    background: Float[Tensor, "H W 3"],
    box: PixelBox,
    *,
    mode: CompositeMode = "opacity",
    mask: Float[Tensor, "H W"] | None = None,
) -> Tensor:
    """The composite's pixels inside ``box`` (h, w, 3): what :func:`composite_frame` writes over the photo."""
    rgb, alpha = render_out["rgb"], render_out["opacity"]
    rows, cols = box.slices
    bg = background[rows, cols].to(rgb)
    match mode:
        case "opacity":
            patch = rgb + (1.0 - alpha)[..., None] * bg
        case "mask":
            if mask is None:
                raise ValueError("composite mode 'mask' needs the frame's ground-truth mask (H, W)")
            if mask.shape != background.shape[:2]:
                raise ValueError(f"mask must be {tuple(background.shape[:2])}, got {tuple(mask.shape)}")
            z = mask[rows, cols].to(rgb)[..., None]
            patch = bg + z * (rgb - alpha[..., None] * bg)
        case _:
            assert_never(mode)
    return patch


@dataclass
class FrameRender:
    """A frame's composite and the render it came from.

    Attributes:
        image: (H, W, 3) composite in [0, 1] (the background photo when ``empty``).
        box: the rendered pixel box.
        rgb: (h, w, 3) premultiplied render inside the box (subset pixels carry gradient).
        opacity: (h, w) render opacity inside the box.
        empty: True when nothing of the object can be seen (empty box, or zero-area mask in mask mode).
        subset: (N, 2) long (row, col) box-relative indices of the pixels rendered this step, or None (all).
    """

    image: Tensor
    box: PixelBox
    rgb: Tensor
    opacity: Tensor
    empty: bool
    subset: Tensor | None = None

    def detached(self) -> "FrameRender":
        """A copy without autograd history, to pass as ``last_full``."""
        return FrameRender(self.image.detach(), self.box, self.rgb.detach(), self.opacity.detach(), self.empty)


def _default_render_fn() -> Callable[..., dict[str, Tensor]]:
    from codesign.render.renderer import render_rays

    return render_rays


def render_frame(
    field_fn: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]],
    frame,
    *,
    aabb: Float[Tensor, "2 3"],
    renderer_kwargs: dict | None = None,
    rays_subset: int | None = None,
    last_full: FrameRender | None = None,
    mode: CompositeMode = "opacity",
    generator: torch.Generator | None = None,
) -> FrameRender:
    """Render the object into ``frame`` (a :class:`codesign.data.types.Frame`) and composite it, in float32, over
    the pixels of :func:`object_box` (dilated by its default 4 px), with :func:`codesign.render.renderer.render_rays`.

    Args:
        field_fn: field callable ``(x, d) -> (σ, rgb)`` in object coordinates.
        frame: background, intrinsics ``K``, ``obj2cam`` pose and GT ``mask``.
        aabb: (2, 3) object box (samples are taken inside it).
        renderer_kwargs: :class:`~codesign.render.renderer.RenderSettings` keywords (``n_samples``, ``near``, ...);
            ``near``/``far`` default to 0 and 1e3 (the renderer clips them to the AABB).
        rays_subset: if given, render only this many random mask pixels; the rest of the box comes from
            ``last_full`` (rendered here without gradient when None).
        last_full: a previous full :class:`FrameRender` of this frame (e.g. ``result.detached()``).
        mode: compositing mode (module doc).
        generator: random source for the subset (deterministic by seed).

    Returns:
        :class:`FrameRender`; ``empty`` frames carry the background photo and empty tensors.
    """
    render_fn = _default_render_fn()
    dtype = torch.float32
    kw = {"near": 0.0, "far": 1e3, **(renderer_kwargs or {})}
    device = frame.background.device
    box = object_box(frame.K, frame.obj2cam, aabb)
    mask_area = float(frame.mask.sum()) if frame.mask is not None else 0.0
    if box.empty or (mode == "mask" and mask_area <= 0.0):
        z3, z1 = torch.zeros(0, 0, 3, dtype=dtype, device=device), torch.zeros(0, 0, dtype=dtype, device=device)
        return FrameRender(frame.background.to(dtype).clone(), box, z3, z1, True)
    c2w = invert_pose(frame.obj2cam.to(device=device, dtype=dtype))
    aabb_t = torch.as_tensor(aabb, dtype=dtype, device=device)
    pix = box_pixels(box, dtype=dtype, device=device)

    def _render(p: Tensor) -> dict[str, Tensor]:
        o, d = pixel_rays(frame.K, c2w, p)
        return render_fn(o, d, field_fn, RenderSettings(aabb=aabb_t, **kw))

    if rays_subset is None:
        out = _render(pix.reshape(-1, 2))
        rgb = out["rgb"].reshape(box.height, box.width, 3)
        alpha = out["opacity"].reshape(box.height, box.width)
        image = composite_frame({"rgb": rgb, "opacity": alpha}, frame.background.to(dtype), box, mode=mode,
                                mask=frame.mask)
        return FrameRender(image, box, rgb, alpha, False)

    if rays_subset < 1:
        raise ValueError(f"rays_subset must be a positive number of rays, got {rays_subset}")
    rows, cols = box.slices
    inside = frame.mask[rows, cols] > 0.5
    if not bool(inside.any()):
        raise ValueError(
            f"frame {frame.name!r}: no mask pixel inside the object's box; cannot sample rays_subset rays "
            "(check the mask and obj2cam, or render without rays_subset)"
        )
    if last_full is None or last_full.box != box or last_full.empty:
        with torch.no_grad():
            last_full = render_frame(field_fn, frame, aabb=aabb, renderer_kwargs=renderer_kwargs, mode=mode)
    idx = inside.nonzero()
    if rays_subset < idx.shape[0]:
        pick = torch.randperm(idx.shape[0], generator=generator)[:rays_subset].to(idx.device)
        idx = idx[pick]
    out = _render(pix[idx[:, 0], idx[:, 1]])
    rgb = last_full.rgb.detach().clone().to(dtype)
    alpha = last_full.opacity.detach().clone().to(dtype)
    rgb[idx[:, 0], idx[:, 1]] = out["rgb"]
    alpha[idx[:, 0], idx[:, 1]] = out["opacity"]
    image = composite_frame({"rgb": rgb, "opacity": alpha}, frame.background.to(dtype), box, mode=mode,
                            mask=frame.mask)
    return FrameRender(image, box, rgb, alpha, False, subset=idx)
