"""The two co-design backends on the same frames: NeRF perturbation field vs texture optimised through Mitsuba.

    python benchmarks/bench_backends.py [--base CKPT | --train-seconds 90] [--steps 60] [--out results.json]

Both optimise on the default scene's optimisation frames against the same estimator (``zoo:tinyseg_miss``)
with a BCE task loss and a ΔE2000 penalty; both are scored the same way on the held-out frames: the changed
texture rendered by Mitsuba under the training light (uniform), composited over the held-out backgrounds,
through the estimator (IoU at 0.5), and the size of the change (mean / p95 CIEDE2000 on object pixels of the
Mitsuba renders). The NeRF backend's texture is its bake. Wall times are the optimisation loops only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, default=None, help="base-field checkpoint of the default scene (else trained here)")
    ap.add_argument("--train-seconds", type=float, default=90.0)
    ap.add_argument("--steps", type=int, default=60, help="Mitsuba backend Adam steps")
    ap.add_argument("--spp", type=int, default=8)
    ap.add_argument("--frames", type=int, default=6, help="optimisation frames for the Mitsuba backend")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

    from codesign.bake import bake_texture, mesh_texture
    from codesign.crosscheck.mitsuba import mitsuba_scene, render
    from codesign.crosscheck.texture_opt import optimize_texture
    from codesign.config import DEFAULT_SCENE
    from codesign.objectives import task_loss
    from codesign.pipeline import build_frames, change_size, load_base, load_scene, load_scene_estimator, optimise_perturbation, score_frames

    scene = load_scene(DEFAULT_SCENE, {"train": {"max_seconds": args.train_seconds}})
    frames = build_frames(scene)
    est = load_scene_estimator(scene)
    if args.base is not None:
        base, aabb = load_base(args.base)
    else:
        from codesign.pipeline import train_base

        base, _ = train_base(scene, None, quiet=True)
        aabb = base.field.aabb
    tex0 = mesh_texture(scene.mesh)

    @torch.no_grad()
    def heldout(texture) -> dict:
        imgs, before = [], []
        for f in frames.heldout:
            for tex, out in ((tex0, before), (texture, imgs)):
                rgb, alpha = render(mitsuba_scene(scene.mesh, tex, f.K, f.obj2cam, light="uniform", spp=64), spp=64)
                rgb, a = torch.as_tensor(rgb), torch.as_tensor(alpha)[..., None]
                out.append(rgb * a + (1 - a) * f.background)
        imgs, before = torch.stack(imgs), torch.stack(before)
        masks = torch.stack([f.mask for f in frames.heldout])
        s = score_frames(est, imgs, masks)
        ch = change_size(before, imgs, masks)
        return {"iou": float(s["iou"].mean()), "delta_e_mean": ch["change.delta_e2000.mean"],
                "delta_e_p95": ch["change.delta_e2000.p95"]}

    rows = {"before": heldout(tex0)}
    t0 = time.perf_counter()
    pert, m, _ = optimise_perturbation(scene, base, aabb, frames.train, est, quiet=True, heldout=frames.heldout)
    t_nerf = time.perf_counter() - t0
    baked = bake_texture(pert.delta_rgb, scene.mesh, texture_size=512)
    rows["nerf"] = heldout(baked) | {"wall_s": t_nerf, "steps": m["optimize.steps"]}

    loss = lambda p, mask: task_loss("bce", p, mask)  # noqa: E731
    t0 = time.perf_counter()
    tex_mi, hist = optimize_texture(scene.mesh, tex0, frames.train[: args.frames], est, loss, steps=args.steps, spp=args.spp,
                                    delta_e_lambda=0.05, budget_lambda=1.0, seed=0)
    t_mi = time.perf_counter() - t0
    tex_img = (tex_mi.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
    rows["mitsuba"] = heldout(tex_img) | {"wall_s": t_mi, "steps": args.steps}

    print("| backend | held-out IoU (Mitsuba renders) | mean ΔE2000 | p95 ΔE2000 | optimisation s | steps |")
    print("|---|---|---|---|---|---|")
    for k, r in rows.items():
        print(f"| {k} | {r['iou']:.3f} | {r['delta_e_mean']:.2f} | {r['delta_e_p95']:.2f} | {r.get('wall_s', 0):.1f} | {r.get('steps', 0)} |")
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
