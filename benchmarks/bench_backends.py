"""The two co-design backends on the same frames: NeRF perturbation field vs texture optimised through Mitsuba.

    python benchmarks/bench_backends.py [--base CKPT | --train-seconds 90] [--steps 60] [--out results.json]

Both optimise on the default scene's optimisation frames against the same estimator (``zoo:tinyseg_miss``)
with the same objective: the scene's task loss (BCE) and budget (``codesign.pipeline.make_budget``: RMS of the
change, ΔE2000 hinge and per-pixel soft bound), the same expectation over transformations (batches of
``batch_frames`` frames, ``jitter_variants`` object-pose variants per frame, the scene's photometric jitter)
and the same learning rate and step count unless ``--lr``/``--steps`` say otherwise (``--legacy`` runs the
Mitsuba backend as it was first benchmarked: 6 fixed frames, texture-space L2 + ΔE penalty, no jitter).
Measured (base /tmp run, 25.3 dB; shared 2-core CPU, wall times noisy): NeRF 0.854 held-out IoU, mean / p95
ΔE2000 2.86 / 9.33, 81 s; Mitsuba backend (this setting, lr 0.01, 4 spp) 0.844, 3.29 / 8.45, 411 s; lr 0.02
0.845, 4.65 / 10.65; ``--legacy`` (60 steps, 8 spp, 6 frames, lr 0.02) 0.279, 1.45 / 8.81, 49 s: the old
setting was under-optimised (no EOT, few steps, a texture-space budget that does not see the render).
Both are scored the same way on the held-out frames: the changed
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
    ap.add_argument("--steps", type=int, default=None, help="Mitsuba backend Adam steps (default: the scene's optimize.steps)")
    ap.add_argument("--lr", type=float, default=None,
                    help="Mitsuba backend Adam learning rate, sRGB texel units (default: the scene's optimize.lr)")
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--delta-scale", type=int, default=8, help="the texture change lives at 1/delta_scale resolution")
    ap.add_argument("--frames", type=int, default=0, help="optimisation frames for the Mitsuba backend (0: all)")
    ap.add_argument("--legacy", action="store_true", help="the first Mitsuba backend setting (see the module doc)")
    ap.add_argument("--skip-nerf", action="store_true", help="only the Mitsuba backend (tuning)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

    from codesign.bake import bake_texture, mesh_texture
    from codesign.crosscheck.mitsuba import mitsuba_scene, render
    from codesign.crosscheck.texture_opt import TextureEOT, TexturePenalty, TextureSchedule, optimize_texture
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
    o = scene.cfg.optimize
    if not args.skip_nerf:
        t0 = time.perf_counter()
        pert, m, _ = optimise_perturbation(scene, base, aabb, frames.train, est, quiet=True, heldout=frames.heldout)
        t_nerf = time.perf_counter() - t0
        baked = bake_texture(pert.delta_rgb, scene.mesh, texture_size=512)
        rows["nerf"] = heldout(baked) | {"wall_s": t_nerf, "steps": m["optimize.steps"]}

    from codesign.optim.problem import PhotometricJitter
    from codesign.pipeline import make_budget

    loss = lambda p, mask: task_loss(o.loss, p, mask)  # noqa: E731
    train = frames.train[: args.frames] if args.frames else frames.train
    steps = args.steps or o.steps
    lr = args.lr if args.lr is not None else o.lr
    if args.legacy:
        kw = dict(penalty=TexturePenalty(delta_e_lambda=0.05, budget_lambda=1.0))
    else:
        kw = dict(penalty=TexturePenalty(budget=make_budget(scene)),
                  eot=TextureEOT(batch_frames=o.batch_frames, pose_variants=o.jitter_variants,
                                 pose_jitter_deg=o.pose_jitter_deg, pose_jitter_m=o.pose_jitter_m,
                                 photometric=PhotometricJitter(o.brightness, o.contrast, o.white_balance, o.noise_std)))
    t0 = time.perf_counter()
    tex_mi, hist = optimize_texture(scene.mesh, tex0, train, est, loss,
                                    TextureSchedule(steps=steps, lr=lr, spp=args.spp, delta_scale=args.delta_scale, seed=0),
                                    **kw)
    t_mi = time.perf_counter() - t0
    tex_img = (tex_mi.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
    last = hist[-10:]
    rows["mitsuba"] = heldout(tex_img) | {"wall_s": t_mi, "steps": steps, "lr": lr, "spp": args.spp,
                                          "train_iou_last10": float(np.mean([h["iou"] for h in last])) if last else float("nan"),
                                          "legacy": bool(args.legacy)}

    print("| backend | held-out IoU (Mitsuba renders) | mean ΔE2000 | p95 ΔE2000 | optimisation s | steps |")
    print("|---|---|---|---|---|---|")
    for k, r in rows.items():
        print(f"| {k} | {r['iou']:.3f} | {r['delta_e_mean']:.2f} | {r['delta_e_p95']:.2f} | {r.get('wall_s', 0):.1f} | {r.get('steps', 0)} |")
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
