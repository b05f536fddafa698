"""Cost of one co-design step against frame size, with the object at the same size in pixels.

    python benchmarks/bench_resolution.py [--base CKPT] [--train-seconds 60] [--sizes 128x128 320x320 640x480]
                                          [--estimators zoo:tinyseg_miss zoo:tinydet_miss] [--quick] [--out FILE]

Frames of the default scene's can are made at each size with the focal length of the default 128x128, 50° frames
(137 px), so the can covers the same pixels at every size and only the frame around it grows. Each step is what
``codesign optimize`` runs (:class:`codesign.optim.problem.CodesignObjective` with the default scene's settings:
cached geometry, 4 frames, colour jitter, the budget), forward and backward; the estimator gets each whole
frame at its card's input size (or, with ``--crop-scale`` and a fully convolutional card, a window around the
object). Median over ``--repeats`` steps after one warm-up step, one process, this machine.
The ratio column is each size's step time over the 128x128 one of the same estimator.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

FOCAL_PX = 64.0 / math.tan(math.radians(25.0))  # the default scene's 128x128 frames at 50° field of view


def _size(text: str) -> tuple[int, int]:
    w, _, h = text.partition("x")
    return int(w), int(h)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, default=None, help="base-field checkpoint (else trained here)")
    ap.add_argument("--train-seconds", type=float, default=60.0)
    ap.add_argument("--sizes", nargs="+", default=["128x128", "320x320", "640x480"])
    ap.add_argument("--estimators", nargs="+", default=["zoo:tinyseg_miss", "zoo:tinydet_miss"])
    ap.add_argument("--crop-scale", type=float, default=0.0,
                    help="optimize.crop_scale for fully convolutional cards (e.g. 2 with zoo:ppocr_det): the step reads a window")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.quick:
        args.train_seconds, args.repeats = min(args.train_seconds, 8.0), 2

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import torch._dynamo  # noqa: F401  (before pyrender's EGL context; see estimators/make_zoo.py)

    from codesign.adapters.registry import load_estimator
    from codesign.config import DEFAULT_SCENE, resolve_path
    from codesign.data.frames import FrameCameras, make_frames
    from codesign.optim.eot import LightJitter
    from codesign.optim.problem import (CodesignObjective, EOTSettings, ObjectiveFrames, ObjectiveRender,
                                       PhotometricJitter)
    from codesign.pipeline import load_base, load_scene, make_budget, make_perturbation, train_base
    from codesign.stages.codesign import task_loss

    torch.manual_seed(args.seed)
    over = {"train": {"max_seconds": args.train_seconds}}
    if args.quick:  # a smoke run: a rough base field is enough to time the step
        over["views"] = {"count": 50}
    scene = load_scene(DEFAULT_SCENE, over)
    if args.base is not None:
        base, aabb = load_base(args.base)
    else:
        base, m = train_base(scene, None, quiet=True)
        aabb = base.field.aabb
        print(f"base field trained {args.train_seconds:.0f} s: held-out object PSNR {m['base.heldout.psnr']:.2f} dB")
    f, o = scene.cfg.frames, scene.cfg.optimize
    frames = {}
    for size in args.sizes:
        w, h = _size(size)
        fov = 2.0 * math.degrees(math.atan(w / 2.0 / FOCAL_PX))
        cameras = FrameCameras(resolution=(w, h), fov_deg=fov, distance=f.distance, max_tilt_deg=f.max_tilt_deg)
        fs = make_frames(scene.mesh, train_backgrounds=list(f.train_backgrounds), heldout_backgrounds=[],
                         per_background=f.per_background if not args.quick else 1, cameras=cameras, seed=args.seed,
                         base_dir=scene.cfg.base_dir)
        frames[size] = (fov, fs)
    rows = []
    for spec in args.estimators:
        est = load_estimator(resolve_path(spec, scene.cfg.base_dir, what="estimator card", from_cli=True))
        ref = None
        for size in args.sizes:
            fov, fs = frames[size]
            obj = CodesignObjective(
                perturbation=make_perturbation(scene, aabb), base=base.field, frames=ObjectiveFrames(fs.train),
                estimator=est,
                task_loss=task_loss(o.loss, est.task), budget=make_budget(scene),
                render=ObjectiveRender(aabb, base.renderer_kwargs(), o.composite, o.use_cache, o.rays_per_step,
                                       args.crop_scale if est.card.input.multiple_of is not None else 0.0),
                eot=EOTSettings(o.batch_frames, o.jitter_variants, o.pose_jitter_deg, o.pose_jitter_m,
                                PhotometricJitter(o.brightness, o.contrast, o.white_balance, o.noise_std),
                                LightJitter(p=o.light_jitter), seed=args.seed))
            params = [p for p in obj.perturbation.parameters() if p.requires_grad]
            gen = torch.Generator().manual_seed(args.seed)
            times = []
            for k in range(args.repeats + 1):
                t0 = time.perf_counter()
                loss, _ = obj(k, gen)
                loss.backward()
                for p in params:
                    p.grad = None
                if k:
                    times.append(time.perf_counter() - t0)
            t = statistics.median(times)
            ref = t if ref is None else ref
            obj_px = statistics.median(float(v.target.sum()) for v in obj.variants)
            rows.append({"estimator": spec, "size": size, "fov_deg": round(fov, 1), "object_px_median": obj_px,
                         "crop_scale": obj.crop_scale, "window_px": obj.window, "step_s": t, "ratio_to_first": t / ref})
            print(f"{spec} {size}: {t * 1000:.1f} ms per step (object {obj_px:.0f} px)", flush=True)
    print("\n| estimator | frame | field of view | object px (median) | step ms | ratio |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['estimator']} | {r['size']} | {r['fov_deg']}° | {r['object_px_median']:.0f} | "
              f"{1000 * r['step_s']:.1f} | {r['ratio_to_first']:.2f} |")
    from codesign.bench import cpu_model, git_commit, machine_info

    commit, cpu = git_commit(), cpu_model()
    doc = {"benchmark": "resolution", "command": "python benchmarks/bench_resolution.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "commit": commit, "cpu": cpu, "rows": rows,
           "machine": platform.machine(), "cpus": os.cpu_count(), "threads": torch.get_num_threads(),
           "torch": torch.__version__, "seed": args.seed, "machine_info": machine_info()}
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
