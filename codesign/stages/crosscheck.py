"""The cross-check stage: Mitsuba 3 renders of the original and the baked mesh under several lights, scored by
the same estimator (does the change hold up outside the NeRF?), and the NeRF's fidelity to Mitsuba.

Inputs: the baked mesh, the held-out frames, the estimator, the NeRF's held-out IoU gain; the base field for
the fidelity figures. Outputs: ``images/mitsuba/`` (:func:`codesign.crosscheck.compare.crosscheck`); metrics
``crosscheck.<light>.*``, ``crosscheck.transfer_ratio``, ``crosscheck.fidelity.*``, ``crosscheck.variant``,
``timing.crosscheck_s`` (``crosscheck_skipped`` without the mitsuba extra). A done stage has nothing to load.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from codesign.base_field import BaseModel
from codesign.data.types import Frame
from codesign.progress import say
from codesign.runfolder import RunFolder
from codesign.scene import Scene
from codesign.scoring import render_composites
from codesign.stages import Stage

__all__ = ["CrosscheckStage", "fidelity"]


@dataclass
class CrosscheckStage(Stage):
    """Mitsuba renders of the original and the baked texture under each light; transfer ratio; fidelity."""

    name = "crosscheck"

    scene: Scene
    baked_mesh: Any
    frames: list[Frame]  # the held-out frames (the first crosscheck.max_frames of them)
    estimator: Any
    nerf_gain: float
    base: BaseModel | None = None
    aabb: Tensor | None = None
    spp: int | None = None  # default: crosscheck.spp
    quiet: bool = False

    def compute(self, run: RunFolder) -> tuple[dict, dict[str, Any]]:
        from codesign.data.procedural import mesh_texture

        try:
            from codesign.crosscheck import compare
            from codesign.crosscheck.mitsuba import available_variant

            variant = available_variant()
        except ImportError as exc:  # the mitsuba extra is not installed
            return {}, {"crosscheck_skipped": str(exc)}
        scene, cc = self.scene, self.scene.cfg.crosscheck
        spp = self.spp or cc.spp
        sel = self.frames[: cc.max_frames] if cc.max_frames else self.frames
        t0 = time.perf_counter()
        say(self.quiet, f"Mitsuba cross-check ({variant}): {len(sel)} frames x {len(cc.lights)} lights")
        tex_before = mesh_texture(scene.mesh)
        tex_after = mesh_texture(self.baked_mesh)
        renders = compare.CrosscheckRenders(lights=cc.lights, spp=spp, seed=scene.cfg.scene.seed,
                                            out_dir=run.file("images/mitsuba"))
        m = compare.crosscheck(sel, scene.mesh, tex_before, tex_after, self.estimator, renders=renders,
                               nerf_gain=self.nerf_gain, progress=not self.quiet)
        flat = {f"crosscheck.{k}" if not k.startswith("crosscheck.") else k: v for k, v in m.items()}
        flat["timing.crosscheck_s"] = time.perf_counter() - t0
        flat["crosscheck.variant"] = variant
        if self.base is not None and self.aabb is not None:
            flat.update(fidelity(scene, self.base, self.aabb, sel, spp, progress=not self.quiet))
        return flat, flat

    def load(self, run: RunFolder) -> dict:
        return {}


@torch.no_grad()
def fidelity(scene: Scene, base: BaseModel, aabb: Tensor, frames: list[Frame], spp: int, aa: int = 4,
             progress: bool = False) -> dict:
    """Mitsuba render of the original mesh under the training light vs the base NeRF render of the same frame.

    Both are pixel integrals: Mitsuba's box filter averages its ``spp`` samples over each pixel, so the NeRF is
    rendered with ``aa x aa`` rays per pixel and averaged in linear light (premultiplied).  One ray through the
    pixel centre point-samples a field fitted at the training views' (finer) footprint and aliases: that
    figure is kept as ``psnr_point``.
    """
    from codesign.colour import linear_to_srgb, srgb_to_linear
    from codesign.crosscheck.compare import fidelity as compare_fidelity
    from codesign.crosscheck.mitsuba import mitsuba_scene, render
    from codesign.data.procedural import mesh_texture
    from codesign.geometry.camera import Intrinsics

    def nerf(f: Frame, s: int) -> tuple[Tensor, Tensor]:
        K = f.K
        Ks = Intrinsics(fx=K.fx * s, fy=K.fy * s, cx=K.cx * s, cy=K.cy * s, width=K.width * s, height=K.height * s)
        hs, ws = K.height * s, K.width * s
        fs = f if s == 1 else replace(f, K=Ks, background=torch.zeros(hs, ws, 3), mask=torch.zeros(hs, ws))
        fr = render_composites(base.field, [fs], aabb, base.renderer_kwargs(), "opacity")[0]
        rgb, a = torch.zeros(hs, ws, 3), torch.zeros(hs, ws)
        if not fr.empty:
            rgb[fr.box.slices] = fr.rgb
            a[fr.box.slices] = fr.opacity
        if s == 1:
            return rgb, a
        lin = srgb_to_linear((rgb / a.clamp_min(1e-6)[..., None]).clamp(0.0, 1.0)) * a[..., None]
        lin = lin.reshape(K.height, s, K.width, s, 3).mean((1, 3))
        a = a.reshape(K.height, s, K.width, s).mean((1, 3))
        return linear_to_srgb((lin / a.clamp_min(1e-6)[..., None]).clamp(0.0, 1.0)) * a[..., None], a

    from codesign.progress import bar

    rows = []
    for f in bar(frames[:4], desc="Mitsuba fidelity", unit="frame", enabled=progress):
        rgb, alpha = render(mitsuba_scene(scene.mesh, mesh_texture(scene.mesh), f.K, f.obj2cam,
                                          light="uniform", spp=spp), spp=spp)
        mi_prem, mi_a = torch.as_tensor(rgb) * torch.as_tensor(alpha)[..., None], torch.as_tensor(alpha)
        # Both premultiplied on black; compared where both call the pixel object.
        nerf_rgb, nerf_a = nerf(f, aa)
        row = compare_fidelity(mi_prem, mi_a, nerf_rgb, (nerf_a > 0.5).float())
        point_rgb, point_a = nerf(f, 1)
        row["psnr_point"] = compare_fidelity(mi_prem, mi_a, point_rgb, (point_a > 0.5).float())["psnr"]
        rows.append(row)
    keys = rows[0].keys() if rows else []
    out = {f"crosscheck.fidelity.{k}": float(np.mean([r[k] for r in rows])) for k in keys}
    out["crosscheck.fidelity.nerf_rays_per_pixel"] = aa * aa
    return out
