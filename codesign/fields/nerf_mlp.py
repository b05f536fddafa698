"""The original NeRF MLP (seed 002's configuration), with optional mip-NeRF IPE and BARF's coarse-to-fine window.

Architecture (seed 002 §3.1-3.4): positions are normalised to ``[-1, 1]^3`` of the object's AABB and encoded
with PE, L = 10 (63 values); 8 fully connected ReLU layers of 256; the encoded input is concatenated to the
5th layer's output (it feeds the 6th layer); a linear head gives the raw density and a 256-d feature; the
feature and the encoded direction (PE, L = 4, 27 values) go through one 128-wide ReLU layer to RGB (sigmoid,
so rgb in (0, 1)). Density uses a bounded activation (softplus by default, see
:mod:`codesign.fields.activation`) and is 0 outside the AABB (the object is bounded; the background is never
modelled).

The network's layers are a :class:`NerfLayers`, its input encodings a :class:`NerfEncoding` (frozen settings,
validated when made).

Example:
    >>> f = NerfMLP(aabb=[[-1, -1, -1], [1, 1, 1]], layers=NerfLayers(n_layers=4, width=32, skips=(2,)))
    >>> sigma, rgb = f(torch.zeros(7, 3), torch.tensor([[0.0, 0.0, 1.0]]).expand(7, 3))
    >>> sigma.shape, rgb.shape
    (torch.Size([7]), torch.Size([7, 3]))
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, assert_never

import torch
from torch import Tensor, nn

from codesign.fields.activation import DensityActivation, density_activation
from codesign.render.contraction import CONTRACTIONS, Contraction, contract
from codesign.fields.encoding import (
    IntegratedPositionalEncoding,
    PositionalEncoding,
    aabb_normalize,
    check_aabb,
)

__all__ = ["NerfEncoding", "NerfLayers", "NerfMLP"]

ENCODINGS = ("pe", "ipe")


@dataclass(frozen=True)
class NerfLayers:
    """The layers of a :class:`NerfMLP` (seed 002's: 8 x 256, skip into the 6th layer, 256-d feature, 128-wide
    colour layer)."""

    n_layers: int = 8
    """Trunk depth."""
    width: int = 256
    """Trunk width."""
    skips: tuple[int, ...] = (4,)
    """Trunk layer indices (0-based) whose *output* is concatenated with the encoded input (``(4,)``: the 5th
    layer's output, feeding the 6th); each in ``[0, n_layers - 2]``."""
    feature_dim: int = 256
    """Width of the feature that feeds the colour head."""
    color_width: int = 128
    """Width of the view-dependent colour layer."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "skips", tuple(int(s) for s in self.skips))
        if self.n_layers < 1 or self.width < 1:
            raise ValueError(f"NerfMLP: n_layers and width must be >= 1, got {self.n_layers}, {self.width}")
        if any(s < 0 or s >= self.n_layers - 1 for s in self.skips):
            raise ValueError(
                f"NerfMLP: skips must be in [0, n_layers - 2], got {self.skips} for n_layers={self.n_layers}")
        if self.feature_dim < 1 or self.color_width < 1:
            raise ValueError(
                f"NerfMLP: feature_dim and color_width must be >= 1, got {self.feature_dim}, {self.color_width}")


@dataclass(frozen=True)
class NerfEncoding:
    """The input encodings of a :class:`NerfMLP`: PE of positions and directions (seed 002's L = 10 and 4)."""

    kind: Literal["pe", "ipe"] = "pe"
    """Positions: ``"pe"`` or ``"ipe"`` (mip-NeRF; pass ``cov`` to :meth:`NerfMLP.forward`, else it reduces to PE)."""
    n_freqs_x: int = 10
    """PE bands for positions."""
    n_freqs_d: int = 4
    """PE bands for directions."""
    c2f: bool = False
    """Start with BARF's coarse-to-fine window closed (progress 0); anneal with :meth:`NerfMLP.set_progress`."""

    def __post_init__(self) -> None:
        if self.kind not in ENCODINGS:
            raise ValueError(f"NerfMLP: encoding must be one of {ENCODINGS}, got {self.kind!r}")
        if self.n_freqs_x < 0 or self.n_freqs_d < 0:
            raise ValueError(f"NerfMLP: n_freqs_x and n_freqs_d must be >= 0, got {self.n_freqs_x}, {self.n_freqs_d}")


class NerfMLP(nn.Module):
    """NeRF's 8x256 MLP field ``(x, d) -> (sigma, rgb)``.

    Args:
        aabb: (2, 3) object box [min, max] in metres; inputs are normalised to it.
        layers: trunk depth and width, skips, feature and colour-layer widths (:class:`NerfLayers`: 8 x 256,
            skip ``(4,)``, 256, 128).
        encoding: PE or IPE of positions, the bands of positions and directions, and whether the coarse-to-fine
            window starts closed (:class:`NerfEncoding`: PE, 10 and 4 bands, no window).
        density_act: ``"softplus"`` (default) or ``"trunc_exp"``.
        contraction: ``None`` (the object's box; density 0 outside) or ``"linf"``: a whole, unbounded scene
            (:mod:`codesign.render.contraction`, mip-NeRF 360's MLP on contracted points): points are contracted
            by ``aabb`` and the encoding sees ``contract(x) / 2`` in ``[-1, 1]^3``; ``cov`` is then not supported.

    Attributes:
        encoding: the positions' encoding, ``"pe"`` or ``"ipe"`` (``encoding.kind``).
    """

    def __init__(
        self,
        *,
        aabb: Tensor | list | tuple,
        layers: NerfLayers = NerfLayers(),
        encoding: NerfEncoding = NerfEncoding(),
        density_act: DensityActivation = "softplus",
        contraction: Contraction | None = None,
    ) -> None:
        super().__init__()
        self.register_buffer("aabb", check_aabb(aabb, "NerfMLP"))
        if contraction is not None and contraction not in CONTRACTIONS:
            raise ValueError(f"NerfMLP: contraction must be None or one of {CONTRACTIONS}, got {contraction!r}")
        self.contraction: Contraction | None = contraction
        # Densities per box length (see GridField): σ = act(h) / E, E the box's longest side.
        self.register_buffer("density_scale", 1.0 / (self.aabb[1] - self.aabb[0]).max())
        if not isinstance(layers, NerfLayers) or not isinstance(encoding, NerfEncoding):
            raise TypeError(f"NerfMLP: layers must be a NerfLayers and encoding a NerfEncoding, got "
                            f"{type(layers).__name__}, {type(encoding).__name__}")
        n_layers, width = layers.n_layers, layers.width
        feature_dim, color_width = layers.feature_dim, layers.color_width
        self.encoding: Literal["pe", "ipe"] = encoding.kind
        if encoding.kind == "pe":
            self.enc_x: PositionalEncoding = PositionalEncoding(encoding.n_freqs_x)
        elif encoding.kind == "ipe":
            self.enc_x = IntegratedPositionalEncoding(encoding.n_freqs_x)
        else:
            assert_never(encoding.kind)
        self.enc_d = PositionalEncoding(encoding.n_freqs_d)
        self.skips = layers.skips
        self.density_act: DensityActivation = density_act
        in_x = self.enc_x.out_dim
        trunk = []
        for i in range(n_layers):
            fan_in = in_x if i == 0 else width + (in_x if (i - 1) in self.skips else 0)
            trunk.append(nn.Linear(fan_in, width))
        self.trunk = nn.ModuleList(trunk)
        self.sigma_head = nn.Linear(width, 1)
        self.feature_head = nn.Linear(width, feature_dim)
        self.color = nn.Sequential(
            nn.Linear(feature_dim + self.enc_d.out_dim, color_width), nn.ReLU(), nn.Linear(color_width, 3)
        )
        if encoding.c2f:
            self.set_progress(0.0)

    def set_progress(self, progress: float) -> None:
        """Coarse-to-fine progress in [0, 1]: ``rho = progress * L`` for both the position and direction PE."""
        p = min(max(float(progress), 0.0), 1.0)
        self.enc_x.set_progress(p * self.enc_x.n_freqs)
        self.enc_d.set_progress(p * self.enc_d.n_freqs)

    def _check(self, x: Tensor, name: str) -> None:
        if x.dim() != 2 or x.shape[-1] != 3:
            raise ValueError(f"NerfMLP: {name} must be (N, 3), got shape {tuple(x.shape)}")

    def _trunk(self, x: Tensor, cov: Tensor | None) -> tuple[Tensor, Tensor]:
        """Trunk output (N, width + skip) and the inside-the-AABB mask (N,) at points x (N, 3)."""
        if self.contraction is None:
            xn, inside = aabb_normalize(x, self.aabb)
        else:
            if cov is not None:
                raise ValueError("NerfMLP: cov (integrated PE) is not supported with a scene contraction")
            xn = contract(x, self.aabb) / 2.0
            inside = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
        if cov is not None:
            if self.encoding != "ipe":
                raise ValueError("NerfMLP: cov was given but encoding='pe'; build with encoding=NerfEncoding(kind='ipe')")
            scale = (2.0 / (self.aabb[1] - self.aabb[0])).to(x.dtype)
            e = self.enc_x(xn, cov * scale**2)
        else:
            e = self.enc_x(xn)
        h = e
        for i, layer in enumerate(self.trunk):
            h = torch.relu(layer(h))
            if i in self.skips:
                h = torch.cat([h, e], dim=-1)
        return h, inside

    def feature(self, x: Tensor, cov: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """sigma (N,) and the 256-d colour feature (N, feature_dim) at points x (N, 3)."""
        self._check(x, "x")
        h, inside = self._trunk(x, cov)
        sigma = density_activation(self.sigma_head(h).squeeze(-1), self.density_act) * self.density_scale.to(h.dtype) * inside.to(h.dtype)
        return sigma, self.feature_head(h)

    def density(self, x: Tensor, cov: Tensor | None = None) -> Tensor:
        """sigma (N,) >= 0 at x (N, 3); 0 outside the AABB."""
        return self.feature(x, cov)[0]

    def rgb(self, x: Tensor, d: Tensor, features: Tensor) -> Tensor:
        """rgb (N, 3) in (0, 1) from a feature (N, feature_dim) and unit directions d (N, 3); x is unused."""
        self._check(d, "d")
        return torch.sigmoid(self.color(torch.cat([features, self.enc_d(d)], dim=-1)))

    def forward(self, x: Tensor, d: Tensor, cov: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """x (N, 3) object-space metres, d (N, 3) unit, optional cov (N, 3) diagonal covariance (metres^2)
        -> sigma (N,) >= 0, rgb (N, 3) in (0, 1)."""
        if d.shape != x.shape:
            raise ValueError(f"NerfMLP: d shape {tuple(d.shape)} must match x shape {tuple(x.shape)}")
        sigma, feat = self.feature(x, cov)
        return sigma, self.rgb(x, d, feat)
