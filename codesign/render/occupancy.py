"""Occupancy grid over the object's AABB: which cells can hold matter, so empty samples are never evaluated.

As in instant-ngp, the grid keeps a running density per cell: each update evaluates ``field.density`` at a
random point inside (a subset of) the cells and sets ``grid = max(decay · grid, σ)``; a cell is *occupied*
when its value exceeds ``min(mean(grid), σ_thr)``, where ``σ_thr = -log(1 - α_thr) / cell_size`` is the density
that makes a sample one cell long reach opacity ``α_thr``. The occupied mask is dilated by one cell so thin
surfaces between cell centres are kept. Until the first update every cell counts as occupied.

A whole-scene field (``contraction="linf"``, :mod:`codesign.render.contraction`) gets a grid over the
contracted cube ``[-2, 2]^3`` instead (``aabb`` is then the contraction box, kept as ``scene_box``): points are
contracted before the lookup and cell centres uncontracted before the density is evaluated, and since a cell far
out spans a long stretch of world space, its value is the optical depth across it, ``σ · L`` (``L`` the cell's
world length along the radius), with the threshold ``-log(1 - α_thr)``: a faint, far wall is as occupied as a
dense, near object.

The grid is a buffer-only ``nn.Module`` (it moves with ``.to(device)`` and goes into ``state_dict``); updates
and queries are ``@torch.no_grad()``: nothing here is differentiable.

Example:
    >>> aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    >>> grid = OccupancyGrid(aabb, resolution=16)
    >>> ball = lambda x: 100.0 * (x.norm(dim=-1) < 0.5).float()
    >>> grid.update(ball)
    >>> grid.query(torch.tensor([[0.0, 0.0, 0.0], [0.9, 0.9, 0.9]])).tolist()
    [True, False]
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from jaxtyping import Bool, Float
from torch import Tensor, nn

from codesign.render.contraction import CONTRACTIONS, Contraction, contract, uncontract, world_length_scale

__all__ = ["OccupancyGrid", "dilate"]


def dilate(occupied: Bool[Tensor, "r r r"]) -> Bool[Tensor, "r r r"]:
    """Each cell or any of its 26 neighbours occupied (a 3x3x3 max filter, zero outside the grid), axis by axis:
    the same cells as ``max_pool3d(kernel_size=3, padding=1)``, without its float copy and 27-cell windows."""
    for dim in range(3):
        out, n = occupied.clone(), occupied.shape[dim]
        out.narrow(dim, 1, n - 1).logical_or_(occupied.narrow(dim, 0, n - 1))
        out.narrow(dim, 0, n - 1).logical_or_(occupied.narrow(dim, 1, n - 1))
        occupied = out
    return occupied


class OccupancyGrid(nn.Module):
    """Binary occupancy of a ``resolution³`` grid of cells tiling ``aabb`` (2, 3)."""

    def __init__(
        self,
        aabb: Float[Tensor, "2 3"],
        resolution: int = 64,
        *,
        alpha_threshold: float = 0.01,
        decay: float = 0.95,
        contraction: Contraction | None = None,
    ) -> None:
        super().__init__()
        aabb = torch.as_tensor(aabb, dtype=torch.float32)
        if aabb.shape != (2, 3) or not bool((aabb[1] > aabb[0]).all()):
            raise ValueError(f"aabb must be (2, 3) [min, max] with max > min, got {aabb.tolist()}")
        if resolution < 2:
            raise ValueError(f"occupancy resolution must be >= 2, got {resolution}")
        if not 0.0 < alpha_threshold < 1.0 or not 0.0 <= decay <= 1.0:
            raise ValueError(f"need 0 < alpha_threshold < 1 and 0 <= decay <= 1, got {alpha_threshold}, {decay}")
        if contraction is not None and contraction not in CONTRACTIONS:
            raise ValueError(f"OccupancyGrid: contraction must be None or one of {CONTRACTIONS}, got {contraction!r}")
        self.resolution = int(resolution)
        self.decay = float(decay)
        self.contraction: Contraction | None = contraction
        if contraction is None:
            cell = float((aabb[1] - aabb[0]).min()) / resolution
            self.density_threshold = -math.log1p(-alpha_threshold) / cell
        else:  # values are optical depths across a cell (see the module docstring)
            self.density_threshold = -math.log1p(-alpha_threshold)
            self.register_buffer("scene_box", aabb)
            aabb = torch.tensor([[-2.0] * 3, [2.0] * 3])
        self.register_buffer("aabb", aabb)
        self.register_buffer("density", torch.zeros((resolution,) * 3))
        self.register_buffer("binary", torch.ones((resolution,) * 3, dtype=torch.bool))
        self.register_buffer("n_updates", torch.zeros((), dtype=torch.long))

    @property
    def occupied_fraction(self) -> float:
        return float(self.binary.float().mean())

    def _cell_points(self, flat_idx: Tensor, generator: torch.Generator | None) -> Tensor:
        r = self.resolution
        ijk = torch.stack([flat_idx // (r * r), (flat_idx // r) % r, flat_idx % r], dim=-1).to(self.aabb.dtype)
        jitter = torch.rand(ijk.shape, generator=generator, device=ijk.device, dtype=ijk.dtype)
        lo, hi = self.aabb[0], self.aabb[1]
        return lo + (ijk + jitter) / r * (hi - lo)

    @torch.no_grad()
    def update(
        self,
        density_fn: Callable[[Tensor], Tensor],
        *,
        fraction: float = 1.0,
        generator: torch.Generator | None = None,
        chunk: int = 2**16,
    ) -> None:
        """EMA update from ``density_fn(x (N, 3)) -> σ (N,)``.

        The first update visits every cell; later ones visit ``fraction`` of the cells drawn at random plus as
        many occupied cells (instant-ngp's schedule), so a cheap update per few training steps suffices.
        """
        n = self.resolution**3
        device = self.density.device
        if int(self.n_updates) == 0 or fraction >= 1.0:
            idx = torch.arange(n, device=device)
        else:
            k = max(1, int(fraction * n))
            rand_idx = torch.randint(0, n, (k,), generator=generator, device=device)
            occ = torch.nonzero(self.binary.reshape(-1)).squeeze(-1)
            if occ.numel() > 0:
                pick = torch.randint(0, occ.numel(), (k,), generator=generator, device=device)
                rand_idx = torch.cat([rand_idx, occ[pick]])
            idx = torch.unique(rand_idx)
        pts = self._cell_points(idx, generator)
        if self.contraction is None:
            sig = torch.cat([density_fn(p).reshape(-1).to(self.density) for p in pts.split(chunk)])
        else:  # σ at the world point times the world length of the cell there: the cell's optical depth
            box = self.scene_box
            cell = 4.0 / self.resolution * 0.5 * float((box[1] - box[0]).max())  # inside the box, world units
            sig = torch.cat([density_fn(uncontract(p, box)).reshape(-1).to(self.density)
                             * (cell * world_length_scale(p)).to(self.density) for p in pts.split(chunk)])
        flat = self.density.reshape(-1)
        flat[idx] = torch.maximum(flat[idx] * self.decay, sig)
        self.n_updates += 1
        thr = min(float(flat.mean()), self.density_threshold)
        self.binary = dilate(self.density > thr)

    @torch.no_grad()
    def query(self, x: Float[Tensor, "N 3"]) -> Bool[Tensor, "N"]:
        """Whether each point lies in an occupied cell (points outside the box are never occupied; with a
        contraction every point is inside the contracted cube)."""
        if self.contraction is not None:
            x = contract(x, self.scene_box)
        lo, hi = self.aabb[0].to(x), self.aabb[1].to(x)
        u = (x - lo) / (hi - lo)
        inside = ((u >= 0) & (u <= 1)).all(dim=-1)
        r = self.resolution
        ijk = (u * r).long().clamp(0, r - 1)
        occ = self.binary.to(x.device)[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
        return inside & occ
