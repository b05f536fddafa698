"""Fields: nn.Modules ``(x (N,3) metres, d (N,3) unit) -> (sigma (N,) >= 0, rgb (N,3) in [0,1])``.

``GridField`` is the fast default (its settings: ``GridSpec``, ``GridMLPSpec``); ``NerfMLP`` is the original NeRF
MLP (with optional IPE and coarse-to-fine PE; its settings: ``NerfLayers``, ``NerfEncoding``). Every field also
has ``density(x)``, ``feature(x) -> (sigma, feature)``, ``rgb(x, d, feature)`` and an ``aabb`` (2, 3) buffer.
"""

from codesign.fields.activation import density_activation, trunc_exp
from codesign.fields.encoding import (
    IntegratedPositionalEncoding,
    PositionalEncoding,
    SphericalHarmonics,
    c2f_weights,
    conical_frustum_gaussian,
    pixel_radius,
)
from codesign.fields.grid import GridEncoding, GridField, GridMLPSpec, GridSpec, finest_grid_resolution
from codesign.fields.nerf_mlp import NerfEncoding, NerfLayers, NerfMLP

__all__ = [
    "GridEncoding",
    "GridField",
    "GridMLPSpec",
    "GridSpec",
    "IntegratedPositionalEncoding",
    "NerfEncoding",
    "NerfLayers",
    "NerfMLP",
    "PositionalEncoding",
    "SphericalHarmonics",
    "c2f_weights",
    "conical_frustum_gaussian",
    "density_activation",
    "finest_grid_resolution",
    "pixel_radius",
    "trunc_exp",
]
