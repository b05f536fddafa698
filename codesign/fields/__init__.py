"""Fields: nn.Modules ``(x (N,3) metres, d (N,3) unit) -> (sigma (N,) >= 0, rgb (N,3) in [0,1])``.

``GridField`` is the fast default; ``NerfMLP`` is the original NeRF MLP (with optional IPE and
coarse-to-fine PE). Every field also has ``density(x)``, ``feature(x) -> (sigma, feature)``,
``rgb(x, d, feature)`` and an ``aabb`` (2, 3) buffer.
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
from codesign.fields.grid import GridEncoding, GridField, finest_grid_resolution
from codesign.fields.nerf_mlp import NerfMLP

__all__ = [
    "GridEncoding",
    "GridField",
    "IntegratedPositionalEncoding",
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
