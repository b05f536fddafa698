"""Mitsuba cross-check renders: spp vs error vs time, and fidelity to the flat (training-light) pyrender render.

Usage::

    .venv/bin/python benchmarks/bench_mitsuba.py [--size 128] [--spp 1 2 4 8 16 32 64] [--ref-spp 1024]
        [--lights uniform key_warm] [--repeats 5] [--views 8] [--out F.json]

1. **spp sweep.** The default procedural can (``codesign.data.procedural.make_can``) at 0.3 m, 40 deg horizontal
   field of view, ``--size`` square image.  For each light and spp: PSNR of the sRGB render against a
   ``--ref-spp`` render with another seed, over the reference's object pixels (alpha > 0.5); alpha's mean
   absolute error; and the wall time of one cross-check render (``mitsuba_scene`` + ``render``: scene build,
   ``mi.load_dict``, render, sRGB conversion), median and best of ``--repeats`` after one warm-up render
   (the warm-up pays the JIT compilation; Dr.Jit caches kernels on disk, so a first run is slower).
   The goal: a 128x128 render at the chosen spp in <= 1 s after JIT.
2. **Gradient step.** Forward + backward time of one differentiable render (``texture_opt``), 8 spp.
3. **Fidelity.** ``--views`` views spread over the sphere around the can: Mitsuba under ``"uniform"`` at 64 spp
   vs pyrender's flat render (``codesign.data.synth.render_mesh``): mask IoU (goal >= 0.98) and object PSNR
   (goal >= 25 dB) per view, mean and minimum; also the PSNR after a 0.5 px Gaussian blur of the Mitsuba render,
   and against pyrender's render with ``supersample=4`` / ``8`` (the pixel's texture average in linear light),
   which isolates the cause: pyrender's plain render filters the texture with GL mip-maps built from sRGB
   texels (isotropic, so overblurred on surfaces seen at a slant) and resolves MSAA in sRGB.

The machine is shared: timings are noisy, so the best repeat is shown beside the median.  Prints Markdown tables
and a JSON object (also written to ``--out``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy import ndimage  # noqa: E402

from codesign.crosscheck.compare import fidelity  # noqa: E402
from codesign.crosscheck.mitsuba import mitsuba_module, mitsuba_scene, render  # noqa: E402
from codesign.data.procedural import make_can  # noqa: E402
from codesign.evaluation import psnr  # noqa: E402
from codesign.geometry.camera import Intrinsics, invert_pose  # noqa: E402
from codesign.io import atomic_write_json  # noqa: E402


def _look_at(eye: np.ndarray, target: np.ndarray) -> torch.Tensor:
    """OpenGL camera-to-world pose at ``eye`` looking at ``target`` with +z up (y up when looking along z)."""
    back = (eye - target) / np.linalg.norm(eye - target)
    up = np.array([0.0, 0.0, 1.0]) if abs(back[2]) < 0.999 else np.array([0.0, 1.0, 0.0])
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, np.cross(back, right), back, eye
    return torch.from_numpy(c2w)


def _views(n: int, distance: float) -> list[torch.Tensor]:
    """Object-to-camera poses on a Fibonacci sphere around the origin."""
    out = []
    for i in range(n):
        z = 1.0 - 2.0 * (i + 0.5) / n
        phi = math.pi * (3.0 - math.sqrt(5.0)) * (i + 0.5)
        d = np.array([math.sqrt(1 - z * z) * math.cos(phi), math.sqrt(1 - z * z) * math.sin(phi), z])
        out.append(invert_pose(_look_at(distance * d, np.zeros(3))))
    return out


def spp_sweep(can, K: Intrinsics, pose: torch.Tensor, lights: list[str], spps: list[int], ref_spp: int, repeats: int) -> list[dict]:
    rows = []
    for light in lights:
        ref_rgb, ref_a = render(mitsuba_scene(can, None, K, pose, light=light, spp=ref_spp), seed=12345)
        obj = ref_a > 0.5
        for spp in spps:
            render(mitsuba_scene(can, None, K, pose, light=light, spp=spp), seed=0)  # warm-up: JIT compile
            times = []
            for r in range(repeats):
                t0 = time.perf_counter()
                rgb, alpha = render(mitsuba_scene(can, None, K, pose, light=light, spp=spp), seed=1 + r)
                times.append(time.perf_counter() - t0)
            rows.append(
                {
                    "light": light,
                    "spp": spp,
                    "psnr_db": psnr(rgb, ref_rgb, obj),
                    "alpha_mae": float((alpha - ref_a).abs().mean()),
                    "time_s_median": statistics.median(times),
                    "time_s_best": min(times),
                }
            )
            print(f"  {light:16s} spp {spp:4d}: {rows[-1]['psnr_db']:6.2f} dB, {rows[-1]['time_s_median']:.3f} s", flush=True)
    return rows


def grad_step_time(can, K: Intrinsics, pose: torch.Tensor, spp: int, repeats: int) -> dict | None:
    """Forward + backward of one differentiable render (texture -> sRGB composite -> sum), after warm-up."""
    from codesign.crosscheck.mitsuba import has_ad_variant, mesh_texture, texture_array
    from codesign.crosscheck.texture_opt import DifferentiableRender, composite_srgb

    if not has_ad_variant():
        return None
    tex = torch.from_numpy(texture_array(mesh_texture(can), max_size=512))
    r = DifferentiableRender(can, K, pose, texture_shape=tuple(tex.shape[:2]), light="uniform", spp=spp)
    bg = torch.zeros(K.height, K.width, 3)
    times = []
    for i in range(repeats + 1):
        x = tex.clone().requires_grad_(True)
        t0 = time.perf_counter()
        composite_srgb(r(x, seed=i), bg).sum().backward()
        times.append(time.perf_counter() - t0)
    return {"spp": spp, "texture": list(tex.shape[:2]), "time_s_median": statistics.median(times[1:]), "time_s_best": min(times[1:])}


def fidelity_check(can, K: Intrinsics, poses: list[torch.Tensor], spp: int) -> dict:
    from codesign.data.synth import MeshRenderer

    flat = MeshRenderer(can, "flat")
    per_view = []
    for pose in poses:
        ref, mask, _ = flat.render(K, pose)
        rgb, alpha = render(mitsuba_scene(can, None, K, pose, light="uniform", spp=spp), seed=0)
        f = fidelity(rgb, alpha, ref, mask)
        both = (alpha > 0.5) & (mask > 0.5)
        blurred = torch.from_numpy(ndimage.gaussian_filter(rgb.numpy(), (0.5, 0.5, 0)))
        f["psnr_blur05_db"] = psnr(blurred, ref, both)
        f["bias_rgb"] = (rgb - ref)[both].mean(0).tolist()
        # The cause: against pyrender's own render supersampled S x S and averaged in linear light (the pixel's
        # true texture integral), Mitsuba agrees; pyrender's plain render (GL mip-maps built from sRGB texels,
        # isotropic trilinear lookup, sRGB MSAA resolve) does not.
        for S in (4, 8):
            ss, ss_mask, _ = flat.render(K, pose, supersample=S)
            sel = both & (ss_mask > 0.5)
            f[f"psnr_vs_ss{S}_db"] = psnr(rgb, ss, sel)
            f[f"pyrender_vs_ss{S}_db"] = psnr(ref, ss, sel)
        per_view.append(f)
    keys = ("mask_iou", "psnr", "psnr_blur05_db", "psnr_vs_ss4_db", "psnr_vs_ss8_db", "pyrender_vs_ss4_db", "pyrender_vs_ss8_db")
    return {
        "views": len(poses),
        "spp": spp,
        **{f"{k}_mean": float(np.mean([v[k] for v in per_view])) for k in keys},
        **{f"{k}_min": float(np.min([v[k] for v in per_view])) for k in keys},
        "bias_rgb_mean": np.mean([v["bias_rgb"] for v in per_view], axis=0).tolist(),
        "per_view": per_view,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32, 64])
    ap.add_argument("--ref-spp", type=int, default=1024)
    ap.add_argument("--lights", nargs="+", default=["uniform", "key_warm", "two_lights_cool"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--fidelity-spp", type=int, default=64)
    ap.add_argument("--out", type=str, default=None)
    args = ap.parse_args()

    mi, dr = mitsuba_module()
    can = make_can()
    K = Intrinsics.from_fov(math.radians(40.0), args.size, args.size)
    pose = invert_pose(_look_at(np.array([0.25, 0.1, 0.12]) * 0.3 / np.linalg.norm([0.25, 0.1, 0.12]), np.zeros(3)))
    print(f"variant {mi.variant()}, {args.size}x{args.size}, {os.cpu_count()} CPUs (shared: timings are noisy)")
    rows = spp_sweep(can, K, pose, args.lights, args.spp, args.ref_spp, args.repeats)
    print("\n| light | spp | PSNR vs ref (dB) | alpha MAE | time median (s) | time best (s) |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['light']} | {r['spp']} | {r['psnr_db']:.2f} | {r['alpha_mae']:.4f} | {r['time_s_median']:.3f} | {r['time_s_best']:.3f} |")

    grad = grad_step_time(can, K, pose, 8, args.repeats)
    if grad is not None:
        print(f"\ndifferentiable render (uniform, {grad['spp']} spp, texture {grad['texture']}): forward+backward "
              f"{grad['time_s_median']:.3f} s median, {grad['time_s_best']:.3f} s best")

    fid = None
    try:
        fid = fidelity_check(can, K, _views(args.views, 0.3), args.fidelity_spp)
    except Exception as e:  # pyrender / EGL missing: the sweep above still stands
        print(f"\nfidelity check skipped: pyrender flat render unavailable ({e})")
    if fid is not None:
        print(f"\nFidelity, Mitsuba 'uniform' ({fid['spp']} spp) vs pyrender flat, {fid['views']} views of the default can:")
        print("| metric | mean | min | goal |")
        print("|---|---:|---:|---:|")
        print(f"| mask IoU | {fid['mask_iou_mean']:.4f} | {fid['mask_iou_min']:.4f} | >= 0.98 |")
        print(f"| object PSNR (dB) | {fid['psnr_mean']:.2f} | {fid['psnr_min']:.2f} | >= 25 |")
        print(f"| object PSNR, Mitsuba blurred 0.5 px (dB) | {fid['psnr_blur05_db_mean']:.2f} | {fid['psnr_blur05_db_min']:.2f} | - |")
        for S in (4, 8):
            print(f"| object PSNR vs pyrender {S}x linear supersample (dB) | {fid[f'psnr_vs_ss{S}_db_mean']:.2f} | "
                  f"{fid[f'psnr_vs_ss{S}_db_min']:.2f} | - |")
            print(f"| pyrender plain vs its {S}x linear supersample (dB) | {fid[f'pyrender_vs_ss{S}_db_mean']:.2f} | "
                  f"{fid[f'pyrender_vs_ss{S}_db_min']:.2f} | - |")
        print(f"mean signed colour difference Mitsuba - pyrender (R, G, B): {np.round(fid['bias_rgb_mean'], 4).tolist()}")

    result = {
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "variant": mi.variant()},
        "size": args.size,
        "ref_spp": args.ref_spp,
        "sweep": rows,
        "grad_step": grad,
        "fidelity": fid,
    }
    print("\n" + json.dumps({k: v for k, v in result.items() if k != "fidelity"} | {"fidelity": {k: v for k, v in (fid or {}).items() if k != "per_view"}}))
    if args.out:
        atomic_write_json(args.out, result)


if __name__ == "__main__":
    main()
