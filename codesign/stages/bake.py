"""The bake stage: bake the perturbation into the mesh's UV texture and check the baked mesh.

Inputs: the perturbation, the base field, the held-out frames, the estimator. Outputs: ``texture/baked.obj``
with its MTL and texture (written last, after them), ``texture/texture.png`` and
``texture/texture_before.png``, the baked mesh's composites in the held-out frames
(``images/heldout_NN_baked.png``); metrics ``bake.*`` (PSNR of the baked mesh's render against the perturbed
NeRF, held-out scores on baked-mesh renders), ``timing.bake_s``. A done stage loads ``texture/baked.obj``.
The texture baking itself is :mod:`codesign.bake`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from codesign.base_field import BaseModel
from codesign.data.types import Frame
from codesign.io import encode_png
from codesign.progress import say
from codesign.runfolder import RunFolder
from codesign.scene import Scene
from codesign.scoring import frames_tensors, save_images, score_frames, targets
from codesign.stages import Stage

__all__ = ["BakeStage"]


@dataclass
class BakeStage(Stage):
    """Bake Δ into the texture; the result is the baked mesh (``trimesh.Trimesh``)."""

    name = "bake"
    outputs = ("texture/baked.obj",)

    scene: Scene
    perturbation: nn.Module
    base: BaseModel
    aabb: Tensor
    frames: list[Frame]  # the held-out frames
    estimator: Any
    quiet: bool = False

    def compute(self, run: RunFolder) -> tuple[Any, dict[str, Any]]:
        from codesign.bake import bake_check, bake_texture, export_textured_mesh, mesh_texture
        from codesign.data.procedural import load_mesh
        from codesign.data.synth import render_mesh
        from codesign.fields.perturbation import PerturbedField
        from codesign.io import atomic_write_bytes
        from codesign.progress import bar

        scene, base, frames, quiet = self.scene, self.base, self.frames, self.quiet
        perturbed = PerturbedField(base.field, self.perturbation)
        t0 = time.perf_counter()
        tex_before = mesh_texture(scene.mesh)
        # The perturbation is smooth: evaluate it on at most a 1024² texel grid and upsample bilinearly.
        size = min(1024, max(tex_before.size))
        tex = bake_texture(self.perturbation.delta_rgb, scene.mesh, texture_size=size, progress=not quiet)
        atomic_write_bytes(run.file("texture/texture_before.png"), encode_png(tex_before.convert("RGB")))
        obj = export_textured_mesh(scene.mesh, tex, run.path / "texture", name="baked")
        atomic_write_bytes(run.file("texture/texture.png"), encode_png(tex))
        baked = load_mesh(str(obj))
        checks = []
        for f in bar(frames[:4], desc="bake: check vs NeRF", unit="frame", enabled=not quiet):
            try:
                checks.append(bake_check(baked, perturbed, f.K, f.obj2cam, aabb=self.aabb,
                                         renderer_kwargs=base.renderer_kwargs(), supersample=scene.cfg.views.supersample))
            except ValueError:  # the base NeRF sees nothing of the object in this frame (an untrained field)
                continue
        if not checks:
            checks = [{"psnr": float("nan"), "mask_iou": 0.0}]
        imgs, orig = [], []
        for f in bar(frames, desc="bake: render baked mesh", unit="frame", enabled=not quiet):
            rgb, mask, _ = render_mesh(baked, f.K, f.obj2cam)
            m = mask[..., None]
            imgs.append(rgb * m + (1 - m) * f.background)
            orig.append(f.image if f.image is not None else f.background)
        images = torch.stack(imgs)
        sil = frames_tensors(frames)[1]
        scores = score_frames(self.estimator, images, targets(frames), silhouettes=sil)
        mesh_before = score_frames(self.estimator, torch.stack(orig), targets(frames), silhouettes=sil)
        save_images(run, "baked", frames, images, scores["prob"])
        metrics = {
            "bake.psnr_vs_nerf": float(np.mean([c["psnr"] for c in checks])),
            "bake.psnr_vs_nerf_min": float(np.min([c["psnr"] for c in checks])),
            "bake.mask_iou_vs_nerf": float(np.mean([c["mask_iou"] for c in checks])),
            "bake.heldout.before.iou": float(mesh_before["iou"].mean()),
            "bake.heldout.after.iou": float(scores["iou"].mean()),
            "bake.heldout.after.mean_prob": float(scores["mean_prob"].mean()),
            "bake.heldout.before.success_rate": float(mesh_before["success"].mean()),
            "bake.heldout.after.success_rate": float(scores["success"].mean()),
            "bake.texture_eval_size": size,
            "bake.mesh": str(run.final / "texture" / obj.name),
            "timing.bake_s": time.perf_counter() - t0,
        }
        say(quiet, f"baked texture: PSNR vs perturbed NeRF {metrics['bake.psnr_vs_nerf']:.1f} dB; held-out IoU on "
                   f"baked-mesh renders {metrics['bake.heldout.before.iou']:.3f} → {metrics['bake.heldout.after.iou']:.3f}")
        return baked, metrics

    def load(self, run: RunFolder) -> Any:
        from codesign.data.procedural import load_mesh

        return load_mesh(str(run.path / self.outputs[0]))
