"""Mitsuba 3 cross-check of a baked texture change: physically based renders under several lights.

This package is the only importer of ``mitsuba`` and ``drjit``; they are imported lazily on first use (so
``import codesign.crosscheck`` works without them) and a missing install raises an ImportError naming the
``codesign[mitsuba]`` extra.  :func:`codesign.crosscheck.mitsuba.mitsuba_module` is the only caller of
``mi.set_variant``.

* :mod:`.mitsuba` -- scene dicts from our cameras, named lights, rendering to sRGB + alpha.
* :mod:`.compare` -- :func:`crosscheck` (IoU before/after per light), :func:`transfer_ratio`, :func:`fidelity`.
* :mod:`.texture_opt` -- differentiable Mitsuba renders bridged to torch (``dr.wrap``) and
  :func:`optimize_texture`.
"""

from codesign.crosscheck.compare import CrosscheckRenders, composite, crosscheck, fidelity, mask_iou, transfer_ratio
from codesign.crosscheck.mitsuba import LIGHTS, available_variant, has_ad_variant, mitsuba_module, mitsuba_scene, render, select_variant
from codesign.crosscheck.texture_opt import DifferentiableRender, optimize_texture

__all__ = [
    "LIGHTS",
    "mitsuba_scene",
    "render",
    "mitsuba_module",
    "available_variant",
    "select_variant",
    "has_ad_variant",
    "CrosscheckRenders",
    "crosscheck",
    "transfer_ratio",
    "fidelity",
    "mask_iou",
    "composite",
    "DifferentiableRender",
    "optimize_texture",
]
