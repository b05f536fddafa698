"""The original NeRF MLP (seed 002's configuration), with optional mip-NeRF IPE and BARF's coarse-to-fine window.

Architecture (seed 002 §3.1-3.4): positions are normalised to ``[-1, 1]^3`` of the object's AABB and encoded
with PE, L = 10 (63 values); 8 fully connected ReLU layers of 256; the encoded input is concatenated to the
5th layer's output (it feeds the 6th layer); a linear head gives the raw density and a 256-d feature; the
feature and the encoded direction (PE, L = 4, 27 values) go through one 128-wide ReLU layer to RGB (sigmoid,
so rgb in (0, 1)). Density uses a bounded activation (softplus by default, see
:mod:`codesign.fields.activation`) and is 0 outside the AABB (the object is bounded; the background is never
modelled).

Example:
    >>> f = NerfMLP(aabb=[[-1, -1, -1], [1, 1, 1]], width=32, n_layers=4, skips=(2,))
    >>> sigma, rgb = f(torch.zeros(7, 3), torch.tensor([[0.0, 0.0, 1.0]]).expand(7, 3))
    >>> sigma.shape, rgb.shape
    (torch.Size([7]), torch.Size([7, 3]))
"""

from __future__ import annotations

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

__all__ = ["NerfMLP"]


class NerfMLP(nn.Module):
    """NeRF's 8x256 MLP field ``(x, d) -> (sigma, rgb)``.

    Args:
        aabb: (2, 3) object box [min, max] in metres; inputs are normalised to it.
        n_layers: trunk depth (8).
        width: trunk width (256).
        skips: trunk layer indices (0-based) whose *output* is concatenated with the encoded input (``(4,)``:
            the 5th layer's output, feeding the 6th).
        n_freqs_x: PE bands for positions (10).
        n_freqs_d: PE bands for directions (4).
        feature_dim: width of the feature that feeds the colour head (256).
        color_width: width of the view-dependent colour layer (128).
        encoding: ``"pe"`` or ``"ipe"`` (mip-NeRF; pass ``cov`` to :meth:`forward`, else it reduces to PE).
        density_act: ``"softplus"`` (default) or ``"trunc_exp"``.
        c2f: start with the coarse-to-fine window closed (progress 0); anneal with :meth:`set_progress`.
        contraction: ``None`` (the object's box; density 0 outside) or ``"linf"``: a whole, unbounded scene
            (:mod:`codesign.render.contraction`, mip-NeRF 360's MLP on contracted points): points are contracted
            by ``aabb`` and the encoding sees ``contract(x) / 2`` in ``[-1, 1]^3``; ``cov`` is then not supported.
    """

    def __init__(
        self,
        *,
        aabb: Tensor | list | tuple,
        n_layers: int = 8,
        width: int = 256,
        skips: tuple[int, ...] = (4,),
        n_freqs_x: int = 10,
        n_freqs_d: int = 4,
        feature_dim: int = 256,
        color_width: int = 128,
        encoding: Literal["pe", "ipe"] = "pe",
        density_act: DensityActivation = "softplus",
        c2f: bool = False,
        contraction: Contraction | None = None,
    ) -> None:
        super().__init__()
        self.register_buffer("aabb", check_aabb(aabb, "NerfMLP"))
        if contraction is not None and contraction not in CONTRACTIONS:
            raise ValueError(f"NerfMLP: contraction must be None or one of {CONTRACTIONS}, got {contraction!r}")
        self.contraction: Contraction | None = contraction
        # Densities per box length (see GridField): σ = act(h) / E, E the box's longest side.
        self.register_buffer("density_scale", 1.0 / (self.aabb[1] - self.aabb[0]).max())
        if n_layers < 1 or width < 1:
            raise ValueError(f"NerfMLP: n_layers and width must be >= 1, got {n_layers}, {width}")
        if any(s < 0 or s >= n_layers - 1 for s in skips):
            raise ValueError(f"NerfMLP: skips must be in [0, n_layers - 2], got {skips} for n_layers={n_layers}")
        self.encoding = encoding
        if encoding == "pe":
            self.enc_x: PositionalEncoding = PositionalEncoding(n_freqs_x)
        elif encoding == "ipe":
            self.enc_x = IntegratedPositionalEncoding(n_freqs_x)
        else:
            assert_never(encoding)
        self.enc_d = PositionalEncoding(n_freqs_d)
        self.skips = tuple(int(s) for s in skips)
        self.density_act: DensityActivation = density_act
        in_x = self.enc_x.out_dim
        layers = []
        for i in range(n_layers):
            fan_in = in_x if i == 0 else width + (in_x if (i - 1) in self.skips else 0)
            layers.append(nn.Linear(fan_in, width))
        self.trunk = nn.ModuleList(layers)
        self.sigma_head = nn.Linear(width, 1)
        self.feature_head = nn.Linear(width, feature_dim)
        self.color = nn.Sequential(
            nn.Linear(feature_dim + self.enc_d.out_dim, color_width), nn.ReLU(), nn.Linear(color_width, 3)
        )
        if c2f:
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
                raise ValueError("NerfMLP: cov was given but encoding='pe'; build with encoding='ipe'")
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
