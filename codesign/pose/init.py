"""Silhouette initialisation of noisy cameras: aim every camera at the point its mask says the object is at.

An object-centric capture sees the object near the middle of every view, and its masks say where. Given noisy
camera-to-world poses and the views' masks, :func:`aim_at_silhouettes`

1. casts, from each noisy camera, the ray through its mask's centroid (the coverage-weighted mean of its pixel
   ray directions),
2. takes the object's centre ``X`` where it is known (the field's box centre), or else the world point nearest
   to all those rays in least squares (closed form, 3x3), and
3. turns each camera about its own centre by the smallest rotation that puts ``X`` on its centroid ray.

Step 3 is a correction on the right of each pose (``c2w @ [Q 0; 0 1]``), like the noise it undoes: it removes a
camera's pan and tilt error (its image shift), whatever its size. It leaves roll, the camera centre and the
viewpoint to the photometric refinement (:func:`codesign.pose.joint.train_joint`). Measured
(``benchmarks/bench_pose.py --init silhouette``, 100 views of the can at BARF's 0.15): mean rotation error
12.96 -> 7.42 deg before any training.

The centroid of a silhouette is the projection of the object's centre exactly for a centrally symmetric object
under orthographic projection, and only nearly so under perspective.

Example:
    >>> import torch
    >>> from codesign.geometry.camera import Intrinsics
    >>> K = Intrinsics.from_fov(0.7, 32, 32)
    >>> c2w = torch.eye(4)[None].repeat(2, 1, 1); c2w[0, :3, 3] = torch.tensor([0.0, 0.0, 1.0])
    >>> c2w[1, :3, :3] = torch.tensor([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]); c2w[1, :3, 3] = torch.tensor([1.0, 0, 0])
    >>> masks = torch.zeros(2, 32, 32); masks[:, 14:18, 14:18] = 1
    >>> out = aim_at_silhouettes(c2w, masks, [K, K])
    >>> torch.allclose(out.point, torch.zeros(3), atol=1e-5), out.c2w.shape
    (True, torch.Size([2, 4, 4]))
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from codesign.geometry.camera import Intrinsics, pixel_rays
from codesign.geometry.lie import so3_exp

__all__ = ["SilhouetteAim", "silhouette_rays", "nearest_point", "aim_at_silhouettes"]


@dataclass
class SilhouetteAim:
    """Outcome of :func:`aim_at_silhouettes`.

    Attributes:
        c2w: (N, 4, 4) the aimed poses (camera centres unchanged).
        point: (3,) the point the cameras were aimed at (given, or nearest to all centroid rays).
        turn_deg: (N,) the rotation applied to each camera, degrees.
        miss: (N,) distance of ``point`` from each noisy camera's centroid ray, in units of the camera's
            distance to it (sine of the angle by which the camera missed it).
    """

    c2w: Tensor
    point: Tensor
    turn_deg: Tensor
    miss: Tensor


def silhouette_rays(c2w: Tensor, masks: Tensor, intrinsics: list[Intrinsics]) -> tuple[Tensor, Tensor]:
    """Origins (N, 3) and unit directions (N, 3) of the rays through each mask's centroid, in world axes.

    The direction is the coverage-weighted mean of the mask's pixel ray directions (fractional masks count by
    their coverage). Raises ``ValueError`` for a view whose mask is empty.
    """
    n = c2w.shape[0]
    if masks.ndim != 3 or masks.shape[0] != n or len(intrinsics) != n:
        raise ValueError(
            f"silhouette_rays: need (N, H, W) masks and N intrinsics for {n} poses, got masks "
            f"{tuple(masks.shape)} and {len(intrinsics)} intrinsics"
        )
    origins, dirs = [], []
    for i in range(n):
        w = masks[i].to(torch.float64)
        total = float(w.sum())
        if not total > 0:
            raise ValueError(f"silhouette_rays: the mask of view {i} is empty; drop the view or give it a mask")
        o, d = pixel_rays(intrinsics[i], c2w[i].to(torch.float64))
        mean = (d * w[..., None]).sum((0, 1)) / total
        origins.append(o[0, 0])
        dirs.append(mean / mean.norm())
    return torch.stack(origins), torch.stack(dirs)


def nearest_point(origins: Tensor, dirs: Tensor) -> Tensor:
    """(3,) the point with the least sum of squared distances to the lines ``origins + t dirs`` (unit dirs).

    Raises ``ValueError`` when the lines are (nearly) parallel, which leaves the point undetermined.
    """
    eye = torch.eye(3, dtype=dirs.dtype, device=dirs.device)
    P = eye - dirs[:, :, None] * dirs[:, None, :]  # (N, 3, 3) projectors orthogonal to each line
    A, b = P.sum(0), (P @ origins[..., None]).sum(0)[:, 0]
    ev = torch.linalg.eigvalsh(A)
    if not float(ev[0]) > 1e-6 * float(ev[-1]):
        raise ValueError("nearest_point: the centroid rays are (nearly) parallel; views from several directions are needed")
    return torch.linalg.solve(A, b)


def _turn(a: Tensor, b: Tensor) -> Tensor:
    """(N, 3, 3) the smallest rotations taking unit vectors ``a`` to unit vectors ``b``: about ``a x b`` by
    their angle (``so3_exp``; exactly ``I`` where they coincide)."""
    v = torch.linalg.cross(a, b)
    s = v.norm(dim=-1, keepdim=True)
    angle = torch.atan2(s, (a * b).sum(-1, keepdim=True))
    return so3_exp(torch.where(s > 0, v * angle / s.clamp_min(1e-300), torch.zeros_like(v)))


def aim_at_silhouettes(
    c2w: Tensor, masks: Tensor, intrinsics: list[Intrinsics], *, point: Tensor | None = None
) -> SilhouetteAim:
    """Turn each camera about its centre so that the object's centre lies on its centroid ray (module docs).

    Args:
        c2w: (N, 4, 4) noisy camera-to-world poses (OpenGL axes), N >= 2 from different directions.
        masks: (N, H, W) object masks or coverages in [0, 1], none empty.
        intrinsics: one per view.
        point: (3,) the object's centre in world axes where it is known (the centre of the box the field is
            built in); ``None``: the point nearest to the noisy centroid rays. That estimate carries the
            rays' noise: each misses by about (camera distance) x (rotation noise), and the point averages
            those misses (13 mm off from 24 cameras 0.2 m away at BARF's 0.15 rad, measured), and every camera
            is then aimed that far off.

    Returns:
        :class:`SilhouetteAim`; ``c2w`` in the input's dtype.
    """
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or c2w.shape[0] < 2:
        raise ValueError(f"aim_at_silhouettes: need (N, 4, 4) poses with N >= 2, got {tuple(c2w.shape)}")
    T = c2w.to(torch.float64)
    o, d = silhouette_rays(T, masks, intrinsics)
    X = nearest_point(o, d) if point is None else torch.as_tensor(point, dtype=torch.float64).reshape(3)
    R = T[:, :3, :3]
    to_x = X - o
    dist = to_x.norm(dim=-1)
    # Both directions in camera axes: the centroid ray now, and where it should point.
    a = (d[:, None, :] @ R)[:, 0]
    b = ((to_x / dist[:, None])[:, None, :] @ R)[:, 0]
    Q = _turn(a, b)  # Q a = b: the new rotation R Q sends the centroid's camera direction a to X
    out = T.clone()
    out[:, :3, :3] = R @ Q
    miss = torch.linalg.cross(to_x, d).norm(dim=-1) / dist
    turn = torch.rad2deg(torch.arccos(((a * b).sum(-1)).clamp(-1, 1)))
    return SilhouetteAim(c2w=out.to(c2w.dtype), point=X.to(c2w.dtype), turn_deg=turn, miss=miss)
