"""Co-design step benchmarks on the default scene: (c) cached frozen geometry vs full re-render, (d) rays per
step vs gradient cosine to the full-image gradient vs time.

    python benchmarks/bench_codesign.py [--base CKPT] [--train-seconds 90] [--quick] [--out results.json]

(c) For each weight threshold of the cache: kept samples, max/mean absolute colour error of the cached render
    against a full re-render of base + Δ (goal ≤ 1/255), time of one step (forward + backward) and the speed-up.
(d) For N random rays inside the mask per step (seed 001 used N = 12000; the rest of the image comes from the
    last full render), the cosine between the task-loss gradient w.r.t. the perturbation's parameters and the
    full-image gradient (mean over draws), and the time per step relative to rendering every ray of the box.

Timings are medians of repeats, in one process, on this machine; the perturbation is set to a random,
non-zero state so the gradients are not those of the zero initialisation.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _median_time(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, default=None, help="base-field checkpoint (else trained here)")
    ap.add_argument("--train-seconds", type=float, default=90.0)
    ap.add_argument("--estimator", default="zoo:tinyseg_miss")
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--draws", type=int, default=4, help="random ray subsets per N for the cosine")
    ap.add_argument("--rays", type=int, nargs="+", default=[250, 500, 1000, 2000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.quick:
        args.train_seconds, args.frames, args.repeats, args.draws = min(args.train_seconds, 40.0), 1, 2, 2

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from codesign.config import DEFAULT_SCENE
    from codesign.fields.perturbation import PerturbationField, PerturbedField
    from codesign.objectives import task_loss
    from codesign.pipeline import build_frames, load_base, load_scene, load_scene_estimator, train_base
    from codesign.render.cache import FrameCache, cache_vs_full
    from codesign.render.composite import render_frame

    torch.manual_seed(args.seed)
    scene = load_scene(DEFAULT_SCENE, {"train": {"max_seconds": args.train_seconds}},
                       {"estimator": args.estimator} if not args.estimator.startswith("zoo:") else None)
    if args.base is not None:
        base, aabb = load_base(args.base)
    else:
        base, m = train_base(scene, None, quiet=True)
        aabb = base.field.aabb
        print(f"base field trained {args.train_seconds:.0f} s: held-out object PSNR {m['base.heldout.psnr']:.2f} dB")
    frames = build_frames(scene).train[: args.frames]
    estimator = load_scene_estimator(scene)
    rkw = base.renderer_kwargs()

    pert = PerturbationField(aabb)
    with torch.no_grad():  # a non-trivial Δ (the zero init has a special gradient structure)
        for p in pert.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))

    # (c) cached geometry vs full re-render.
    cache_rows = []
    for f in frames:
        rows = cache_vs_full(base.field, pert, f, aabb=aabb, renderer_kwargs=rkw, weight_eps=(1e-2, 1e-3, 1e-4, 1e-5),
                             repeats=args.repeats)
        for r in rows:
            r["frame"] = f.name
        cache_rows += rows
    print("\n(c) cached frozen geometry vs full re-render (one step, forward + backward)\n")
    print("| frame | weight_eps | kept / total samples | max err (1/255) | mean err (1/255) | full step s | cached step s | speed-up |")
    print("|---|---|---|---|---|---|---|---|")
    for r in cache_rows:
        print(f"| {r['frame']} | {r['weight_eps']:.0e} | {r['kept_samples']:.0f} / {r['total_samples']:.0f} | "
              f"{255 * r['max_abs_err']:.3f} | {255 * r['mean_abs_err']:.4f} | {r['t_full_s']:.3f} | {r['t_cache_s']:.4f} | {r['speedup']:.1f} |")

    # (d) rays per step vs gradient cosine to the full-image gradient.
    field = PerturbedField(base.field, pert)
    params = [p for p in pert.parameters() if p.requires_grad]

    def grad_of(frame, subset, gen, last_full):
        for p in params:
            p.grad = None
        fr = render_frame(field, frame, aabb=aabb, renderer_kwargs=rkw, rays_subset=subset, last_full=last_full,
                          generator=gen)
        prob = estimator(fr.image.permute(2, 0, 1)[None])
        loss = task_loss("miss", prob, frame.mask[None])
        loss.backward()
        return torch.cat([p.grad.flatten() for p in params]).clone()

    ray_rows = []
    for f in frames:
        with torch.no_grad():
            last = render_frame(field, f, aabb=aabb, renderer_kwargs=rkw)
        n_mask = int((f.mask > 0.5).sum())
        t_full, g_full = _median_time(lambda: grad_of(f, None, None, None), args.repeats)
        ray_rows.append({"frame": f.name, "rays": "all (box)", "box_rays": last.box.area, "mask_pixels": n_mask,
                         "cosine": 1.0, "t_step_s": t_full, "speedup": 1.0})
        for n in args.rays:
            if n >= n_mask:
                continue
            cosines, times = [], []
            for k in range(args.draws):
                gen = torch.Generator().manual_seed(1000 * k + n)
                t0 = time.perf_counter()
                g = grad_of(f, n, gen, last)
                times.append(time.perf_counter() - t0)
                cosines.append(float(torch.nn.functional.cosine_similarity(g, g_full, dim=0)))
            t = statistics.median(times)
            ray_rows.append({"frame": f.name, "rays": n, "box_rays": last.box.area, "mask_pixels": n_mask,
                             "cosine": statistics.mean(cosines), "cosine_min": min(cosines), "t_step_s": t,
                             "speedup": t_full / max(t, 1e-12)})
    print("\n(d) rays per step vs gradient cosine to the full-image gradient (full-render path)\n")
    print("| frame | rays | mask px | cosine (mean) | cosine (min) | step s | speed-up |")
    print("|---|---|---|---|---|---|---|")
    for r in ray_rows:
        print(f"| {r['frame']} | {r['rays']} | {r['mask_pixels']} | {r['cosine']:.3f} | {r.get('cosine_min', 1.0):.3f} | "
              f"{r['t_step_s']:.3f} | {r['speedup']:.1f} |")

    result = {"env": {"machine": platform.machine(), "cpus": os.cpu_count(), "threads": torch.get_num_threads(),
                      "torch": torch.__version__, "seed": args.seed},
              "cache": cache_rows, "rays": ray_rows, "args": {k: str(v) for k, v in vars(args).items()}}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
