"""Analytic toy scene for the render/train/evaluation tests: a coloured ball seen from a Fibonacci sphere.

Ground truth is ray-traced exactly (ray-sphere intersection), so a perfect field is known in closed form
(:func:`ball_field`) and a trained field can be scored against it. Also a tiny dense voxel field that trains
in seconds on a CPU (the tests' stand-in for the package's fields).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from codesign.data.types import ViewDataset
from codesign.geometry.camera import Intrinsics, pixel_rays

RADIUS = 0.5
AABB = torch.tensor([[-0.6] * 3, [0.6] * 3])


def ball_colour(p: torch.Tensor) -> torch.Tensor:
    """Colour of the ball's surface at points p (..., 3) (a smooth function of the unit normal)."""
    n = p / p.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return (0.5 + 0.4 * torch.stack([n[..., 0], n[..., 1] * n[..., 2], torch.sin(3 * n[..., 2])], -1)).clamp(0, 1)


def ball_field(density: float = 1e4):
    """The exact field of the toy scene: opaque inside the ball, coloured by the direction from the centre."""

    def fn(x, d):
        inside = (x.norm(dim=-1) < RADIUS).to(x.dtype)
        return density * inside, ball_colour(x)

    return fn


def look_at(eye: torch.Tensor, target: torch.Tensor | None = None) -> torch.Tensor:
    target = torch.zeros(3) if target is None else target
    f = (target - eye) / (target - eye).norm()
    up = torch.tensor([0.0, 0.0, 1.0]) if abs(float(f[2])) < 0.99 else torch.tensor([0.0, 1.0, 0.0])
    r = torch.linalg.cross(f, up)
    r = r / r.norm()
    u = torch.linalg.cross(r, f)
    c2w = torch.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = r, u, -f, eye
    return c2w


def sphere_dataset(n_views: int = 12, res: int = 32, dist: float = 2.0, background=(1.0, 1.0, 1.0)) -> ViewDataset:
    """Exact renders of the ball from ``n_views`` directions (Fibonacci lattice) at ``res`` x ``res``."""
    K = Intrinsics.from_fov(math.radians(40.0), res, res)
    imgs, masks, depths, c2ws = [], [], [], []
    bg = torch.tensor(background, dtype=torch.float32)
    for i in range(n_views):
        z = 1 - 2 * (i + 0.5) / n_views
        phi = i * math.pi * (3 - math.sqrt(5))
        r = math.sqrt(1 - z * z)
        eye = dist * torch.tensor([r * math.cos(phi), r * math.sin(phi), z])
        c2w = look_at(eye)
        o, d = pixel_rays(K, c2w)
        b = (o * d).sum(-1)
        disc = b * b - ((o * o).sum(-1) - RADIUS**2)
        hit = disc > 0
        t = -b - torch.sqrt(disc.clamp_min(0))
        p = o + t[..., None] * d
        imgs.append(torch.where(hit[..., None], ball_colour(p), bg))
        masks.append(hit.float())
        depths.append(torch.where(hit, t * -(d @ c2w[:3, 2]), torch.zeros_like(t)))
        c2ws.append(c2w)
    return ViewDataset(
        images=torch.stack(imgs), intrinsics=[K] * n_views, c2w=torch.stack(c2ws), masks=torch.stack(masks),
        depths=torch.stack(depths), names=[f"r_{i:03d}" for i in range(n_views)], aabb=AABB.clone(),
        background=tuple(float(c) for c in background),
    )


class VoxelField(nn.Module):
    """Dense trilinear voxel grid of raw density + colour over ``aabb`` (fast to train; zero-initialised)."""

    def __init__(self, aabb: torch.Tensor = AABB, res: int = 24) -> None:
        super().__init__()
        self.register_buffer("aabb", torch.as_tensor(aabb, dtype=torch.float32))
        self.raw = nn.Parameter(torch.zeros(1, 4, res, res, res))

    def _lookup(self, x: torch.Tensor) -> torch.Tensor:
        u = (x - self.aabb[0].to(x)) / (self.aabb[1] - self.aabb[0]).to(x) * 2 - 1
        g = F.grid_sample(self.raw, u.to(self.raw.dtype).view(1, -1, 1, 1, 3), align_corners=True)
        return g.view(4, -1).T

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return F.softplus(self._lookup(x)[:, 0] * 10.0 - 2.0) * 10.0

    def forward(self, x: torch.Tensor, d: torch.Tensor):
        g = self._lookup(x)
        return F.softplus(g[:, 0] * 10.0 - 2.0) * 10.0, torch.sigmoid(g[:, 1:] * 10.0)
