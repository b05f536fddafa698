"""Functional volume rendering: sampling, log-space compositing, occupancy skipping, ray/image rendering.

The package takes the field as a callable ``field_fn(x, d) -> (sigma, rgb)`` and never imports
:mod:`codesign.fields`.
"""

from codesign.render.occupancy import OccupancyGrid
from codesign.render.renderer import FieldFn, RenderSettings, render_image, render_rays
from codesign.render.sampling import bin_midpoints, merge_bins, sample_pdf, stratified_bins
from codesign.render.volrend import add_density_noise, composite, render_weights

__all__ = [
    "FieldFn",
    "OccupancyGrid",
    "add_density_noise",
    "bin_midpoints",
    "composite",
    "merge_bins",
    "RenderSettings",
    "render_image",
    "render_rays",
    "render_weights",
    "sample_pdf",
    "stratified_bins",
]
