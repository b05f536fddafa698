"""Structure-from-motion check against known poses: photos -> pycolmap -> posed dataset -> NeRF.

1. Synthesise ``--count`` (40) views at ``--res`` (256) px of the YCB soup can (``../shared``; else the
   procedural can) standing in a textured room (:func:`codesign.data.sfm.render_textured_room`: photos on floor,
   walls and ceiling, so SIFT has static texture to match), cameras 0.3 m from the can at 10-70 deg elevation.
2. Run :func:`codesign.data.sfm.build_dataset` on the images alone (OPENCV camera, exhaustive matching,
   automatic GrabCut masks) and time it.
3. Align the recovered cameras to the true ones (Umeyama with scale on the camera centres) and report rotation
   error (deg), camera-centre error (fraction of the camera distance), share registered, focal error, and the
   automatic masks' IoU against the rendered ground-truth masks.
4. Train the base field (GridField, ``--train-seconds`` each) on (a) true poses, (b) recovered poses aligned to
   the true frame (true aabb), (c) true poses moved into the dataset's frame (inverse similarity; SfM aabb),
   (d) the dataset as written (SfM frame, SfM aabb, SfM intrinsics); (b) is compared with (a), (d) with (c), as
   the trainer's speed depends on the scene's scale. Held-out views are every 8th view (posed by the same source
   as the training views). All variants use the same images composited on black by the ground-truth masks, so
   only the cameras differ.

Note (found here, not in this module): with the occupancy grid on, GridField training at metre scale (camera
0.3 m from the can) stalls at ~15 dB held-out however long it trains, while the same views scaled so the
camera distance is 1 reach 20-24 dB; with ``--no-occupancy`` both scales agree (~20.5 dB at 250 steps). So the
(b)-vs-(a) and (d)-vs-(c) pairs are each fair, but compare PSNR only within a pair.

Goals: >= 95 % registered, median rotation error <= 0.5 deg, centre error <= 1 % of the distance, held-out
PSNR on recovered poses within 1 dB of true poses.

Usage:
    .venv/bin/python benchmarks/bench_sfm.py --out OUT.json
    .venv/bin/python benchmarks/bench_sfm.py --train-steps 250 --train-seconds 500 --train-res 128 --batch-rays 2048 --no-occupancy
    .venv/bin/python benchmarks/bench_sfm.py --train-steps 600 --train-res 128 --batch-rays 2048   # occupancy on
    .venv/bin/python benchmarks/bench_sfm.py --count 20 --res 160 --train-seconds 0   # poses only

The machine is shared with other sessions: timings are noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from codesign.data.blender import load_transforms  # noqa: E402
from codesign.data.procedural import load_mesh, make_can  # noqa: E402
from codesign.data.sfm import build_dataset, render_textured_room  # noqa: E402
from codesign.data.types import ViewDataset  # noqa: E402
from codesign.geometry.align import align_cameras, pose_errors  # noqa: E402
from codesign.io import atomic_write_json  # noqa: E402

YCB = REPO.parent / "shared" / "assets" / "ycb" / "005_tomato_soup_can" / "textured.obj"
DISTANCE = 0.3


def _save_png(arr: np.ndarray, path: Path) -> None:
    Image.fromarray((np.asarray(arr) * 255.0).round().astype(np.uint8)).save(path)


def _inverse_similarity(c2w: torch.Tensor, s: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Poses (N, 4, 4) moved by the inverse of ``x -> s R x + t``: centres ``R^T (c - t) / s``, rotations ``R^T R_c``."""
    out = c2w.clone()
    out[:, :3, :3] = R.T @ c2w[:, :3, :3]
    out[:, :3, 3] = (c2w[:, :3, 3] - t) @ R / s
    return out


def _downscale(ds: ViewDataset, res: int) -> ViewDataset:
    """The views at ``res`` x ``res`` px (box filter; masks averaged), intrinsics scaled alike."""
    import torch.nn.functional as F

    if ds.images.shape[1] == res:
        return ds
    f = res / ds.images.shape[1]
    img = F.interpolate(ds.images.permute(0, 3, 1, 2), size=(res, res), mode="area").permute(0, 2, 3, 1).contiguous()
    m = F.interpolate(ds.masks[:, None], size=(res, res), mode="area")[:, 0]
    return ViewDataset(images=img, intrinsics=[K.scaled(f) for K in ds.intrinsics], c2w=ds.c2w, masks=m,
                       names=ds.names, aabb=ds.aabb)


def _train_eval(name: str, train: ViewDataset, held: ViewDataset, seconds: float, steps: int | None, batch: int,
                occupancy: bool) -> dict:
    from codesign.evaluation import evaluate_views
    from codesign.fields import GridField
    from codesign.optim.train import train_field, train_settings

    torch.manual_seed(0)
    field = GridField(aabb=train.aabb)
    with torch.no_grad():  # warm-up outside the timer (the grid may compile its kernel on first use)
        x = train.aabb[0] + torch.rand(64, 3) * (train.aabb[1] - train.aabb[0])
        field(x, torch.nn.functional.normalize(torch.randn(64, 3), dim=-1))
    print(f"  [{name}] training GridField ({steps} steps, at most {seconds:.0f}s) on {len(train)} views ...", flush=True)
    t0 = time.perf_counter()
    r = train_field(field, train, **train_settings(steps=steps, max_seconds=seconds, seed=0, progress=False,
                                                   batch_rays=batch, lr=1e-2, occupancy=occupancy))
    train_s = time.perf_counter() - t0
    ev = evaluate_views(field, held, use_lpips=False, **r.render_kwargs)
    out = {"steps": r.steps, "train_seconds": train_s, "stopped_by": r.stopped_by, "train_psnr": r.psnr, **{k: ev["mean"][k] for k in ("psnr_object", "psnr_full", "ssim")}}
    print(f"  [{name}] {r.steps} steps, held-out object PSNR {out['psnr_object']:.2f} dB", flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=40)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--train-seconds", type=float, default=90.0, help="per NeRF run (a cap when --train-steps is given); 0 skips the NeRF part")
    ap.add_argument("--train-steps", type=int, default=None,
                    help="fixed optimiser steps per NeRF run (fair on a loaded machine: every variant gets the same steps)")
    ap.add_argument("--train-res", type=int, default=None, help="train/evaluate the NeRF on views downscaled to this size")
    ap.add_argument("--batch-rays", type=int, default=4096)
    ap.add_argument("--no-occupancy", action="store_true",
                    help="train without the occupancy grid (at metre scale it culls the can: see the results note)")
    ap.add_argument("--camera", default="OPENCV", choices=["PINHOLE", "OPENCV"])
    ap.add_argument("--matcher", default="exhaustive", choices=["exhaustive", "sequential"])
    ap.add_argument("--mesh", default="auto", help="'auto' (YCB can if present, else procedural), 'procedural' or a file")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads for the NeRF part")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    ap.add_argument("--keep", type=Path, default=None, help="keep the photos and the dataset in this folder")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    if args.mesh == "auto":
        mesh, mesh_name = (load_mesh(str(YCB)), "ycb_005_tomato_soup_can") if YCB.is_file() else (make_can(), "procedural_can")
    elif args.mesh == "procedural":
        mesh, mesh_name = make_can(), "procedural_can"
    else:
        mesh, mesh_name = load_mesh(args.mesh), args.mesh
    t0 = time.perf_counter()
    gt = render_textured_room(mesh, count=args.count, resolution=(args.res, args.res), distance=DISTANCE)
    print(f"[sfm-bench] {mesh_name}: {len(gt)} views at {args.res}px rendered in {time.perf_counter() - t0:.1f}s")

    work = Path(tempfile.mkdtemp(prefix="bench_sfm-")) if args.keep is None else args.keep
    (work / "photos").mkdir(parents=True, exist_ok=True)
    for i, n in enumerate(gt.names):
        _save_png(gt.images[i].numpy(), work / "photos" / n)

    t0 = time.perf_counter()
    summary = build_dataset(work / "photos", work / "dataset", matcher=args.matcher, camera_model=args.camera,
                            auto_masks=True, force=True, verbose=True)
    sfm_s = time.perf_counter() - t0
    ds = load_transforms(summary.transforms)
    index = {n: i for i, n in enumerate(gt.names)}
    idx = [index[Path(n).name] for n in ds.names]
    c2w_true = gt.c2w[idx].double()
    aligned, (s, R, t) = align_cameras(ds.c2w.double(), c2w_true)
    rot, trans = pose_errors(aligned, c2w_true)
    trans_frac = trans / DISTANCE
    K_true = gt.intrinsics[0]
    focal_err = abs(ds.intrinsics[0].fx - K_true.fx) / K_true.fx

    ious = []
    for k, n in enumerate(ds.names):
        a = ds.masks[k].numpy() > 0.5
        b = gt.masks[index[Path(n).name]].numpy() > 0.5
        ious.append(float((a & b).sum() / max((a | b).sum(), 1)))
    ious_a = np.array(ious)

    res: dict = {
        "mesh": mesh_name, "count": args.count, "resolution": args.res, "camera": args.camera, "matcher": args.matcher,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs (shared, timings noisy)",
        "sfm_seconds": sfm_s, "sfm_stage_seconds": summary.seconds,
        "registered": len(summary.registered), "registered_fraction": summary.registered_fraction,
        "unregistered": summary.unregistered, "n_points": summary.n_points,
        "mean_reprojection_error_px": summary.mean_reprojection_error,
        "rotation_error_deg": {"median": float(rot.median()), "mean": float(rot.mean()), "max": float(rot.max())},
        "translation_error_frac": {"median": float(trans_frac.median()), "mean": float(trans_frac.mean()),
                                   "max": float(trans_frac.max())},
        "focal_rel_error": focal_err, "camera_params": summary.camera,
        "auto_mask_iou": {"median": float(np.median(ious_a)), "mean": float(ious_a.mean()), "min": float(ious_a.min())},
    }
    rows = [
        ("registered", f"{len(summary.registered)}/{args.count} ({100 * summary.registered_fraction:.1f} %)", ">= 95 %"),
        ("rotation error median / mean (deg)", f"{float(rot.median()):.3f} / {float(rot.mean()):.3f}", "<= 0.5 median"),
        ("centre error median / mean (% of distance)",
         f"{100 * float(trans_frac.median()):.3f} / {100 * float(trans_frac.mean()):.3f}", "<= 1 %"),
        ("focal length error (%)", f"{100 * focal_err:.3f}", ""),
        ("mean reprojection error (px)", f"{summary.mean_reprojection_error:.3f}", ""),
        ("auto-mask IoU median / mean / min", f"{np.median(ious_a):.3f} / {ious_a.mean():.3f} / {ious_a.min():.3f}", ""),
        (f"SfM time, {args.count} images {args.res}px (s)", f"{sfm_s:.1f} ({', '.join(f'{k} {v:.1f}' for k, v in summary.seconds.items())})", ""),
    ]

    if args.train_seconds > 0:
        # Same images (composited on black by the true masks) and masks for every variant; only the cameras differ.
        masks = gt.masks[idx]
        imgs = gt.images[idx] * masks[..., None]
        held_i = [k for k in range(len(idx)) if k % 8 == 0]
        train_i = [k for k in range(len(idx)) if k % 8 != 0]
        variants = {
            "true_poses": ViewDataset(images=imgs, intrinsics=[K_true] * len(idx), c2w=c2w_true.float(), masks=masks,
                                      names=list(ds.names), aabb=gt.aabb),
            "recovered_aligned": ViewDataset(images=imgs, intrinsics=list(ds.intrinsics), c2w=aligned.float(), masks=masks,
                                             names=list(ds.names), aabb=gt.aabb),
            # The true cameras moved into the dataset's frame by the inverse similarity (x -> R^T (x - t) / s):
            # the reference for "recovered_as_written" at the same scene scale and box.
            "true_poses_in_dataset_frame": ViewDataset(images=imgs, intrinsics=[K_true] * len(idx),
                                                       c2w=_inverse_similarity(c2w_true, s, R, t).float(), masks=masks,
                                                       names=list(ds.names), aabb=ds.aabb),
            "recovered_as_written": ViewDataset(images=imgs, intrinsics=list(ds.intrinsics), c2w=ds.c2w.float(),
                                                masks=masks, names=list(ds.names), aabb=ds.aabb),
        }
        tres = args.train_res or args.res
        res["nerf"] = {"max_train_seconds": args.train_seconds, "train_steps": args.train_steps, "train_res": tres,
                       "batch_rays": args.batch_rays, "occupancy": not args.no_occupancy, "train_views": len(train_i),
                       "heldout_views": len(held_i)}
        for name, v in variants.items():
            v = _downscale(v, tres)
            res["nerf"][name] = _train_eval(name, v.subset(train_i), v.subset(held_i), args.train_seconds,
                                            args.train_steps, args.batch_rays, not args.no_occupancy)
        for name in variants:
            ref = "true_poses_in_dataset_frame" if name == "recovered_as_written" else "true_poses"
            p_true = res["nerf"][ref]["psnr_object"]
            p = res["nerf"][name]["psnr_object"]
            st = res["nerf"][name]["steps"]
            rows.append((f"held-out object PSNR, {name} (dB)", f"{p:.2f} ({p - p_true:+.2f}), {st} steps",
                         "within 1 dB" if name.startswith("recovered") else ""))

    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    print(f"\n{'metric'.ljust(w0)} | {'value'.ljust(w1)} | goal")
    print(f"{'-' * w0}-+-{'-' * w1}-+-----")
    for a, b, c in rows:
        print(f"{a.ljust(w0)} | {b.ljust(w1)} | {c}")
    if args.out is not None:
        atomic_write_json(args.out, res)
        print(f"\nwritten {args.out}")
    else:
        print(json.dumps(res, indent=2, default=str))
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
