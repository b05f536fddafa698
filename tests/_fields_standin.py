"""Small analytic fields and frames shared by the perturbation/composite/cache/bake tests."""

from __future__ import annotations

import torch
from torch import nn

from codesign.data.types import Frame
from codesign.geometry.camera import Intrinsics

AABB = torch.tensor([[-0.3, -0.3, -0.3], [0.3, 0.3, 0.3]])


class Ball(nn.Module):
    """Soft ball of radius 0.2 with a smooth, view-dependent colour pattern; a trainable scale keeps it a Module."""

    def __init__(self, radius: float = 0.2, view_dep: bool = True):
        super().__init__()
        self.radius = radius
        self.view_dep = view_dep
        self.register_buffer("aabb", AABB.clone())
        self.gain = nn.Parameter(torch.tensor(1.0))

    def density(self, x):
        return 200.0 * torch.sigmoid((self.radius - x.norm(dim=-1)) * 200.0) * self.gain

    def forward(self, x, d):
        rgb = torch.stack([0.5 + 0.4 * torch.sin(10 * x[:, 0]), 0.5 + 0.4 * torch.cos(8 * x[:, 1]),
                           0.3 + 0.2 * torch.sin(6 * x[:, 2])], dim=-1)
        if self.view_dep:
            rgb = rgb + 0.05 * d[:, :1]
        return self.density(x), rgb.clamp(0, 1)


def make_frame(width: int = 48, height: int = 40, z: float = -1.2, shift_x: float = 0.0, seed: int = 0) -> Frame:
    """A frame with a random background photo and the ball in front of the camera (object at (shift_x, 0, z))."""
    g = torch.Generator().manual_seed(seed)
    K = Intrinsics(fx=60.0, fy=60.0, cx=width / 2, cy=height / 2, width=width, height=height)
    T = torch.eye(4)
    T[0, 3], T[2, 3] = shift_x, z
    bg = torch.rand(height, width, 3, generator=g)
    # GT mask: pixels whose ray passes within the ball's radius (projected disc).
    u = torch.arange(width) + 0.5
    v = torch.arange(height) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    x = (uu - K.cx) / K.fx * -z - shift_x
    y = (vv - K.cy) / K.fy * -z
    mask = ((x**2 + y**2).sqrt() < 0.2 * 1.02).float()
    return Frame(background=bg, K=K, obj2cam=T, mask=mask, name=f"standin{seed}")
