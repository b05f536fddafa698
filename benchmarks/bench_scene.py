"""Object-only or whole scene, decided by the data: a capture without masks, the object on a table in a room.

1. ``capture``: ``--count`` (64) photos at ``--res`` (256) px of the YCB soup can (``../shared``; else the
   procedural can) standing on a table in a textured room (:func:`codesign.data.sfm.render_textured_room` with
   ``table_height``: photos on floor, walls, ceiling and the table, so every ray sees something), cameras
   ``--distance`` m from the can at 10-70 deg elevation; then ``photos2dataset`` (pycolmap SfM, OPENCV camera,
   exhaustive matching, automatic GrabCut masks) on the photos alone, timed. Two datasets are written beside
   each other from that one SfM run: ``masked/`` as photos2dataset wrote it (``mask_path`` per frame) and
   ``nomask/``: the same transforms.json, images and poses with the masks taken out (a capture without masks).
2. ``train``: ``codesign train nomask/transforms.json`` (the data chooses the whole scene: contracted unbounded
   field, occupancy grid in contracted space, disparity-linear samples beyond the box) and ``codesign train
   masked/transforms.json`` (object-only, the automatic masks), ``--max-seconds`` (300) each, every 8th view
   held out, no video; reports the held-out whole-image PSNR / SSIM of the first and the object PSNR of the
   second (``--also-downscale 2``: the whole scene once more at half resolution, scored at that resolution).
3. ``masks``: the automatic masks against the renderer's exact ones (``truemask/``, the same photos and poses):
   wrong pixels a photo, IoU, and the held-out *reference ceiling* (:func:`mask_stats`); ``train`` adds them and
   the object-only field re-scored on the exact held-out masks.
4. no subcommand: capture and train.

``capture --supersample S``: each photo rendered at S times ``--res`` and box-filtered down, so its edge pixels
blend object and room as a camera's do (the renderer's are either); the exact masks are the coverage above one half.

``capture --defects``: the photos carry a real camera's defects (JPEG at quality 90, each photo's exposure off by
up to +-2 %, a 0.5 px blur). ``train --refine-poses``: the whole scene once more with ``codesign train
--refine-poses``, whose held-out PSNR issue 21 asks to be at least that of the same training at the
structure-from-motion poses on such a capture; ``--steps N`` trains both for N steps instead of
``--max-seconds`` so that a slower stretch of a shared machine does not decide the comparison.

Goals (issue 21 item 2): whole-scene held-out whole-image PSNR >= 24 dB after 300 s; object-only object PSNR
>= 26 dB. The machine is shared: the result file records the load average at the start of each run.

Usage:
    .venv/bin/python benchmarks/bench_scene.py --work /tmp/scene capture
    .venv/bin/python benchmarks/bench_scene.py --work /tmp/scene train --max-seconds 300 --out benchmarks/figures/scene.json
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

YCB = REPO.parent / "shared" / "assets" / "ycb" / "005_tomato_soup_can" / "textured.obj"


def _mesh(spec: str):
    from codesign.data.procedural import load_mesh, make_can

    if spec == "auto":
        return (load_mesh(str(YCB)), "ycb_005_tomato_soup_can") if YCB.is_file() else (make_can(), "procedural_can")
    if spec == "procedural":
        return make_can(), "procedural_can"
    return load_mesh(spec), spec


JPEG_QUALITY = 90
EXPOSURE = 0.02
BLUR_PX = 0.5


def _defects(photo: Image.Image, rng: np.random.Generator) -> Image.Image:
    """``photo`` with defects of a real camera: an exposure off by up to +-2 % (one gain on every channel) and a
    slight blur (Gaussian, sigma 0.5 px); the caller saves it as JPEG (quality 90)."""
    from PIL import ImageFilter

    gain = 1.0 + rng.uniform(-EXPOSURE, EXPOSURE)
    a = np.asarray(photo.filter(ImageFilter.GaussianBlur(BLUR_PX)), dtype=np.float32) * gain
    return Image.fromarray(np.clip(a, 0, 255).round().astype(np.uint8))


def capture(args: argparse.Namespace) -> dict:
    """Render the photos, run photos2dataset, write masked/ and nomask/ under ``args.work``."""
    from codesign.data.sfm import Room, build_dataset, render_textured_room

    mesh, mesh_name = _mesh(args.mesh)
    work = args.work
    photos = work / "photos"
    if photos.exists():
        shutil.rmtree(photos)
    photos.mkdir(parents=True)
    t0 = time.perf_counter()
    room = Room(half_size=args.room_half_size, table_height=args.table_height, table_half_size=args.table_half_size)
    ss = int(args.supersample)
    ds = render_textured_room(mesh, count=args.count, resolution=(args.res * ss, args.res * ss),
                              distance=args.distance, seed=args.seed, room=room)
    if ss > 1:  # a camera's pixels integrate their area: box-filter the render down (exact masks: coverage > 1/2)
        import torch.nn.functional as F

        ds.images = F.avg_pool2d(ds.images.permute(0, 3, 1, 2), ss).permute(0, 2, 3, 1).contiguous()
        ds.masks = (F.avg_pool2d(ds.masks[:, None], ss)[:, 0] > 0.5).float()
    rng = np.random.default_rng(args.seed)
    for name, img in zip(ds.names, ds.images.numpy()):
        photo = Image.fromarray((img * 255.0).round().astype(np.uint8))
        if args.defects:
            _defects(photo, rng).save(photos / f"{Path(name).stem}.jpg", quality=JPEG_QUALITY)
        else:
            photo.save(photos / name)
    t_render = time.perf_counter() - t0
    print(f"rendered {len(ds)} photos at {args.res} px in {t_render:.1f} s -> {photos}", flush=True)
    t0 = time.perf_counter()
    summary = build_dataset(photos, work / "masked", matcher="exhaustive", camera_model="OPENCV", auto_masks=True,
                            force=True, verbose=False)
    t_sfm = time.perf_counter() - t0
    reg = len(summary.registered)
    print(f"photos2dataset: {reg}/{len(ds)} registered in {t_sfm:.1f} s", flush=True)
    nomask = work / "nomask"
    if nomask.exists():
        shutil.rmtree(nomask)
    nomask.mkdir()
    meta = json.loads((work / "masked" / "transforms.json").read_text())
    for fr in meta["frames"]:
        fr.pop("mask_path", None)
    (nomask / "transforms.json").write_text(json.dumps(meta, indent=2) + "\n")
    for sub in ("images", "sparse"):
        shutil.copytree(work / "masked" / sub, nomask / sub)
    # truemask/: the same poses and images with the renderer's exact masks (what the automatic ones aim at).
    true = work / "truemask"
    if true.exists():
        shutil.rmtree(true)
    true.mkdir()
    for sub in ("images", "sparse"):
        shutil.copytree(work / "masked" / sub, true / sub)
    (true / "masks").mkdir()
    exact = {Path(n).stem: m for n, m in zip(ds.names, (ds.masks.numpy() > 0.5))}
    ious = []
    for fr in meta["frames"]:
        stem = Path(fr["file_path"]).stem
        Image.fromarray(exact[stem].astype(np.uint8) * 255).save(true / "masks" / f"{stem}.png")
        fr["mask_path"] = f"masks/{stem}.png"
        auto = np.asarray(Image.open(work / "masked" / "masks" / f"{stem}.png")) > 127
        ious.append(float((auto & exact[stem]).sum() / max(1, (auto | exact[stem]).sum())))
    (true / "transforms.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"automatic masks against the exact ones: IoU median {np.median(ious):.3f}, min {min(ious):.3f}", flush=True)
    return {"mesh": mesh_name, "count": args.count, "res": args.res, "supersample": ss, "distance": args.distance,
            "room_half_size": args.room_half_size, "table_height": args.table_height,
            "table_half_size": args.table_half_size,
            "defects": ({"jpeg_quality": JPEG_QUALITY, "exposure_pm": EXPOSURE, "blur_sigma_px": BLUR_PX}
                        if args.defects else None), "render_s": t_render, "sfm_s": t_sfm, "registered": reg,
            "auto_mask_iou": {"median": float(np.median(ious)), "min": float(min(ious)), "per_view": ious},
            "sfm": summary.as_dict() if hasattr(summary, "as_dict") else {}}


def _train(data: Path, out: Path, seconds: float, threads: int, extra: list[str], steps: int = 0) -> dict:
    budget = ["--steps", str(steps), "--max-seconds", "0"] if steps else ["--max-seconds", f"{seconds:g}"]
    cmd = [sys.executable, "-m", "codesign.cli", "train", str(data), "--out", str(out), *budget,
           "--seed", "0", "--force", *extra]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    load = os.getloadavg()[0]
    print("$ " + " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    sys.stderr.write(res.stderr[-3000:])
    print(res.stdout, flush=True)
    if res.returncode != 0:
        raise SystemExit(f"codesign train failed ({res.returncode})")
    m = json.loads((out / "metrics.json").read_text())
    h = m["heldout"]
    return {"command": " ".join(["codesign", *cmd[3:]]), "wall_s": wall, "load_avg_1min_at_start": load,
            "threads": threads, "scene_model": m.get("scene", {}).get("model", "object (scene file)"), "train_steps": m["train"]["steps"],
            "train_s": m["timing"]["train_s"], "heldout_views": h.get("views"),
            "psnr_full": h["psnr_full"], "psnr_object": h["psnr"], "ssim": h["ssim"],
            "lines": [ln for ln in res.stdout.splitlines() + res.stderr.splitlines()
                      if ln.removeprefix("[codesign] ").startswith(("scene box", "scene model", "depth at", "held-out"))]}


def _sets(args: argparse.Namespace) -> list[str]:
    """``--set KEY=VALUE`` options passed on to every ``codesign train`` run."""
    return [x for kv in args.sets for x in ("--set", kv)]


def mask_stats(work: Path, heldout_every: int = 8) -> dict:
    """The automatic masks (``masked/``) against the renderer's exact ones (``truemask/``): wrong pixels a photo
    (extra + missed), IoU, and on the held-out views the *reference ceiling*: the PSNR between the references
    the two sets of masks make (each photo composited over black by its mask) over the pixels the object PSNR
    scores (the automatic mask dilated 2 px). A field scored on the automatic held-out masks can reach at most
    about this figure however well it models the object."""
    from scipy.ndimage import binary_dilation

    meta = json.loads((work / "truemask" / "transforms.json").read_text())
    extra, missed, ious, mse = [], [], [], []
    for i, fr in enumerate(meta["frames"]):
        stem = Path(fr["file_path"]).stem
        exact = np.asarray(Image.open(work / "truemask" / "masks" / f"{stem}.png")) > 127
        auto = np.asarray(Image.open(work / "masked" / "masks" / f"{stem}.png")) > 127
        extra.append(int((auto & ~exact).sum()))
        missed.append(int((exact & ~auto).sum()))
        ious.append(float((auto & exact).sum() / max(1, (auto | exact).sum())))
        if i % heldout_every == 0:
            photo = np.asarray(Image.open(work / "truemask" / fr["file_path"]), dtype=np.float64)[..., :3] / 255.0
            scored = binary_dilation(auto, np.ones((5, 5), bool))  # evaluation's mask_dilate = 2 (a 5 x 5 max)
            diff = photo * (auto != exact)[..., None]
            mse.append(float((diff[scored] ** 2).mean()))
    psnr = [float(-10.0 * np.log10(max(m, 1e-10))) for m in mse]
    return {"photos": len(ious), "wrong_px_mean": float(np.mean(extra) + np.mean(missed)),
            "extra_px_mean": float(np.mean(extra)), "missed_px_mean": float(np.mean(missed)),
            "iou_median": float(np.median(ious)), "iou_min": float(min(ious)),
            "heldout_reference_ceiling_psnr_db": float(np.mean(psnr)), "heldout_reference_ceiling_per_view": psnr}


def _rescore(run: Path, data: Path, copy: Path) -> dict:
    """``codesign evaluate`` of a copy of ``run`` pointed at ``data`` (the same photos and poses, other masks)."""
    if copy.exists():
        shutil.rmtree(copy)
    shutil.copytree(run, copy)
    state = json.loads((copy / "run.json").read_text())
    state["stages"]["dataset"] = str(data.resolve())
    (copy / "run.json").write_text(json.dumps(state, indent=2) + "\n")
    cmd = [sys.executable, "-m", "codesign.cli", "evaluate", str(copy), "--quiet"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"codesign evaluate failed ({res.returncode}): {res.stderr[-2000:]}")
    ev = json.loads((copy / "metrics.json").read_text())["evaluate"]
    return {"command": f"codesign evaluate {copy} (run.json's dataset -> {data})", "psnr_object": ev["psnr_object"],
            "psnr_full": ev["psnr_full"], "ssim": ev["ssim"]}


def _object_run(work: Path, args: argparse.Namespace) -> dict:
    """The object-only field on the automatic masks, scored on them and on the exact ones, with the masks' figures."""
    obj = _train(work / "masked" / "transforms.json", work / "run_object", args.max_seconds, args.threads,
                 [*_sets(args), "--no-video"])
    print(f"object only (automatic masks): held-out object PSNR {obj['psnr_object']:.2f} dB", flush=True)
    obj["masks"] = mask_stats(work)
    obj["scored_on_exact_masks"] = _rescore(work / "run_object", work / "truemask" / "transforms.json",
                                            work / "run_object_on_truemask")
    print(f"  the same field scored on the exact held-out masks: {obj['scored_on_exact_masks']['psnr_object']:.2f} dB; "
          f"the automatic masks' reference ceiling {obj['masks']['heldout_reference_ceiling_psnr_db']:.2f} dB", flush=True)
    if args.exact_too:
        ex = _train(work / "truemask" / "transforms.json", work / "run_object_truemask", args.max_seconds, args.threads,
                    [*_sets(args), "--no-video"])
        print(f"object only (exact masks): held-out object PSNR {ex['psnr_object']:.2f} dB", flush=True)
        obj["trained_on_exact_masks"] = ex
    return obj


def train(args: argparse.Namespace) -> dict:
    work = args.work
    extra: dict = {}
    if args.no_whole:
        obj = _object_run(work, args)
        return {"object_only": obj, "goals": {"object_only_psnr_object_db": 26.0},
                "met": {"object_only": obj["psnr_object"] >= 26.0}}
    whole = _train(work / "nomask" / "transforms.json", work / "run_whole", args.max_seconds, args.threads,
                   [*_sets(args), "--no-video"], args.steps)
    print(f"whole scene (no masks): held-out whole-image PSNR {whole['psnr_full']:.2f} dB, SSIM {whole['ssim']:.3f}",
          flush=True)
    if args.refine_poses:
        r = _train(work / "nomask" / "transforms.json", work / "run_whole_refine", args.max_seconds, args.threads,
                   [*_sets(args), "--no-video", "--refine-poses"], args.steps)
        m = json.loads((work / "run_whole_refine" / "metrics.json").read_text())
        r["pose"] = {k: m["pose"][k] for k in ("mean_correction_deg", "max_correction_deg", "mean_correction_m",
                                               "frame_drift_deg", "steps")}
        r["pose_s"] = m["timing"]["pose_s"]
        r["psnr_full_test_time_pose"] = m["heldout"]["psnr_full_test_time_pose"]
        print(f"whole scene, --refine-poses: held-out whole-image PSNR {r['psnr_full']:.2f} dB at the given poses "
              f"({r['psnr_full_test_time_pose']:.2f} dB at test-time poses), cameras moved "
              f"{r['pose']['mean_correction_deg']:.3f} deg mean", flush=True)
        extra["whole_scene_refine_poses"] = r
    if args.no_object:
        return {"whole_scene": whole, **extra}
    obj = _object_run(work, args)
    for f in args.also_downscale:
        r = _train(work / "nomask" / "transforms.json", work / f"run_whole_ds{f}", args.max_seconds, args.threads,
                   [*_sets(args), "--no-video", "--downscale", str(f)])
        print(f"whole scene at --downscale {f}: held-out whole-image PSNR {r['psnr_full']:.2f} dB", flush=True)
        extra[f"whole_scene_downscale_{f}"] = r
    return {"whole_scene": whole, "object_only": obj, **extra,
            "goals": {"whole_scene_psnr_full_db": 24.0, "object_only_psnr_object_db": 26.0},
            "met": {"whole_scene": whole["psnr_full"] >= 24.0, "object_only": obj["psnr_object"] >= 26.0}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=REPO / "benchmarks" / "results" / "scene",
                    help="folder for the photos, the datasets and the runs")
    ap.add_argument("--count", type=int, default=64)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--supersample", type=int, default=1,
                    help="capture: render at S x --res and box-filter down, so edge pixels blend as a camera's do")
    ap.add_argument("--distance", type=float, default=0.3)
    ap.add_argument("--room-half-size", type=float, default=0.6)
    ap.add_argument("--table-height", type=float, default=0.35)
    ap.add_argument("--table-half-size", type=float, default=0.15)
    ap.add_argument("--mesh", default="auto", help="'auto' (YCB can if present, else procedural), 'procedural' or a file")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-seconds", type=float, default=300.0, help="training budget of each codesign train run")
    ap.add_argument("--steps", type=int, default=0,
                    help="train the whole-scene runs this many steps instead of --max-seconds (runs compared at equal work)")
    ap.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS of the training runs")
    ap.add_argument("--also-downscale", type=int, nargs="*", default=[],
                    help="also train the whole scene at these --downscale factors (evaluated at the same factor)")
    ap.add_argument("--defects", action="store_true",
                    help="capture: photos with a camera's defects (JPEG quality 90, exposure +-2 %%, blur 0.5 px)")
    ap.add_argument("--refine-poses", action="store_true",
                    help="train: the whole scene once more with --refine-poses (against the structure-from-motion poses)")
    ap.add_argument("--no-object", action="store_true", help="train: skip the object-only run")
    ap.add_argument("--no-whole", action="store_true", help="train: the object-only run alone (automatic masks)")
    ap.add_argument("--exact-too", action="store_true",
                    help="train: the object-only field once more on the renderer's exact masks (truemask/)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="train: pass --set KEY=VALUE to every codesign train run (e.g. train.random_background=false)")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    ap.add_argument("part", nargs="?", choices=["capture", "masks", "train", "all"], default="all")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)

    from codesign.bench import git_commit, machine_info

    result: dict = {"benchmark": "scene", "command": "python " + " ".join([str(Path(sys.argv[0]))] + sys.argv[1:]),
                    "commit": git_commit(), "machine": machine_info()}
    if args.part in ("capture", "all"):
        result["capture"] = capture(args)
        (args.work / "capture.json").write_text(json.dumps(result["capture"], indent=2) + "\n")
    elif (args.work / "capture.json").is_file():
        result["capture"] = json.loads((args.work / "capture.json").read_text())
    if args.part == "masks":
        result["masks"] = mask_stats(args.work)
        print(f"automatic masks: {result['masks']['wrong_px_mean']:.1f} wrong px a photo "
              f"({result['masks']['extra_px_mean']:.1f} extra + {result['masks']['missed_px_mean']:.1f} missed), "
              f"IoU min {result['masks']['iou_min']:.3f}, held-out reference ceiling "
              f"{result['masks']['heldout_reference_ceiling_psnr_db']:.2f} dB", flush=True)
    if args.part in ("train", "all"):
        result.update(train(args))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
