"""Ray-box intersection and NeRF's forward-facing NDC ray mapping.

Rays are ``origins (..., 3)`` and ``directions (..., 3)`` in world space (directions need not be unit; the
``t`` values are in units of the given direction's length, so a point on a ray is ``o + t d``).

Example:
    >>> o = torch.tensor([[0.0, 0.0, 3.0]]); d = torch.tensor([[0.0, 0.0, -1.0]])
    >>> aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    >>> t0, t1, hit = ray_aabb(o, d, aabb)
    >>> t0.tolist(), t1.tolist(), hit.tolist()
    ([2.0], [4.0], [True])
"""

from __future__ import annotations

import torch
from torch import Tensor

from codesign.geometry.camera import Intrinsics

__all__ = ["ray_aabb", "ndc_rays"]


def ray_aabb(origins: Tensor, dirs: Tensor, aabb: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Slab test of rays against an axis-aligned box.

    Args:
        origins: (..., 3) ray origins.
        dirs: (..., 3) ray directions (any non-zero length; components may be exactly 0).
        aabb: (2, 3) box ``[min, max]``; broadcast against the rays.

    Returns:
        ``t_near (...,)``, ``t_far (...,)`` and ``hit (...,)`` bool. For hits, the ray's segment inside the
        (closed) box is ``o + t d`` for ``t`` in ``[t_near, t_far]``, with ``t_near`` clamped at 0, so an origin
        inside the box (camera inside the AABB) gives ``t_near = 0``. A ray hits when that segment is non-empty
        (a ray that only grazes an edge or corner hits with ``t_near == t_far``). Misses, boxes entirely behind
        the origin and zero direction vectors give ``hit = False`` and ``t_near = t_far = 0``, so every output
        is finite.

    A direction component that is exactly 0 makes that axis's slab either the whole line (origin between
    the two planes, inclusive) or empty (origin outside them: the ray is parallel to the slab and misses);
    no division by zero happens, so there is no inf/NaN in values or gradients. ``t_near``/``t_far`` are
    differentiable w.r.t. ``origins`` and ``dirs`` (piecewise: the gradient follows the active planes).
    """
    if origins.shape[-1] != 3 or dirs.shape[-1] != 3:
        raise ValueError(f"ray_aabb: origins and dirs must be (..., 3), got {tuple(origins.shape)} and {tuple(dirs.shape)}")
    if tuple(aabb.shape) != (2, 3):
        raise ValueError(f"ray_aabb: aabb must be (2, 3) [min, max], got {tuple(aabb.shape)}")
    origins, dirs = torch.broadcast_tensors(origins, dirs)
    aabb = aabb.to(dtype=origins.dtype, device=origins.device)
    lo, hi = aabb[0], aabb[1]
    parallel = dirs == 0
    # Safe divisor: the value on the parallel branch is discarded by the where() below, and 1 keeps its
    # gradient finite.
    safe = torch.where(parallel, torch.ones_like(dirs), dirs)
    t0 = (lo - origins) / safe
    t1 = (hi - origins) / safe
    t_min = torch.minimum(t0, t1)
    t_max = torch.maximum(t0, t1)
    inf = torch.full_like(t_min, float("inf"))
    inside_slab = (origins >= lo) & (origins <= hi)
    # Parallel axes: the whole line (-inf, inf) when the origin is within the slab, otherwise empty (inf, -inf).
    t_min = torch.where(parallel, torch.where(inside_slab, -inf, inf), t_min)
    t_max = torch.where(parallel, torch.where(inside_slab, inf, -inf), t_max)
    t_near = t_min.amax(dim=-1).clamp_min(0.0)
    t_far = t_max.amin(dim=-1)
    hit = (t_far >= t_near) & ~parallel.all(dim=-1)
    zero = torch.zeros_like(t_near)
    # A degenerate ray inside the box has t_far = inf; hit is False for it, and the outputs are zeroed.
    return torch.where(hit, t_near, zero), torch.where(hit, t_far, zero), hit


def ndc_rays(K: Intrinsics, origins: Tensor, dirs: Tensor, near: float = 1.0) -> tuple[Tensor, Tensor]:
    """Map rays of a forward-facing scene to normalised device coordinates (NeRF, Mildenhall et al. 2020, App. C).

    The world frame must be the (average) camera frame of an LLFF-style capture: cameras look down -z and
    all content lies beyond the plane ``z = -near`` (the loader in :mod:`codesign.data.llff` rescales the scene
    so that this holds for ``near = 1``). Each origin is first moved along its ray onto that plane, then with
    ``a_x = -2 f_x / W``, ``a_y = -2 f_y / H``:

        o' = (a_x o_x / o_z + b_x,  a_y o_y / o_z + b_y,  1 + 2 near / o_z)
        d' = (a_x (d_x / d_z - o_x / o_z),  a_y (d_y / d_z - o_y / o_z),  -2 near / o_z)

    which is the paper's mapping; the offsets ``b_x = 2 c_x / W - 1`` and ``b_y = 1 - 2 c_y / H`` are 0 for a
    centred principal point (the paper's case) and otherwise keep NDC x, y equal to the pixel's position in
    [-1, 1]. The segment from the near plane to infinity becomes ``o' + t' d'`` for ``t'`` in ``[0, 1)``, and
    NDC z grows from -1 (near plane) to 1 (infinity).

    Args:
        K: intrinsics of the camera whose rays these are (width, height, focal lengths, principal point).
        origins: (..., 3) world ray origins; dirs: (..., 3) directions (length irrelevant) with ``d_z != 0``.
        near: distance of the near plane (``z = -near``), > 0.

    Returns:
        ``(origins_ndc (..., 3), dirs_ndc (..., 3))``, differentiable w.r.t. both inputs.
    """
    if near <= 0:
        raise ValueError(f"ndc_rays: near must be > 0, got {near}")
    if origins.shape[-1] != 3 or dirs.shape[-1] != 3:
        raise ValueError(f"ndc_rays: origins and dirs must be (..., 3), got {tuple(origins.shape)} and {tuple(dirs.shape)}")
    origins, dirs = torch.broadcast_tensors(origins, dirs)
    t = -(near + origins[..., 2]) / dirs[..., 2]
    o = origins + t[..., None] * dirs
    ox, oy, oz = o.unbind(-1)
    dx, dy, dz = dirs.unbind(-1)
    ax, ay = -2.0 * K.fx / K.width, -2.0 * K.fy / K.height
    bx, by = 2.0 * K.cx / K.width - 1.0, 1.0 - 2.0 * K.cy / K.height
    o_ndc = torch.stack([ax * ox / oz + bx, ay * oy / oz + by, 1.0 + 2.0 * near / oz], dim=-1)
    d_ndc = torch.stack([ax * (dx / dz - ox / oz), ay * (dy / dz - oy / oz), -2.0 * near / oz], dim=-1)
    return o_ndc, d_ndc
