"""Benchmark of the pose-refinement plug-in (BARF-style joint refinement, c2f ablation, object-pose refinement).

Scene: the default procedural can (``make_can()``), ``--views`` training views + ``--heldout`` held-out views
rendered with pyrender around it (``render_views``: cameras ``--distance`` m from the can, 40 deg fov).

Noise (BARF's synthetic protocol on Blender scenes): each training camera is perturbed by
``c2w_noisy = c2w @ exp(xi)``, ``xi ~ N(0, sigma^2)`` per component, ``sigma = --noise`` (0.15, BARF's value)
for the rotation part (radians). BARF's translation noise is 0.15 scene units with cameras ~4 units from a
Blender object; ours is scaled to our geometry: ``sigma_t = --noise * distance / 4`` metres (1.1 cm at
0.3 m, ~11 % of the can's 0.1 m height).

Parts (``--parts``, default all, each printed and written to ``benchmarks/results/pose_<part>.json``):

* ``true``   — the field trained on the true poses (reference for held-out PSNR); then object-pose refinement
  on scene frames from ``--obj-rot`` deg / ``--obj-trans`` m noise with that field (``refine_object_pose``).
* ``joint``  — joint field + pose training from the noisy poses with BARF's coarse-to-fine PE window
  (rho 0 -> L over 10-50 % of training): mean/median rotation error (deg) and translation error (fraction of
  the object size = diagonal of the can's bounding box, 0.14 m) after Procrustes alignment; held-out PSNR after test-time pose
  optimisation (held-out poses initialised through the train alignment).
* ``noc2f``  — the same without the c2f window (ablation).

Goals (issue 7): rotation <= 0.5 deg, translation <= 1 % of object size, held-out PSNR within 1 dB of ``true``.
CPU timings on a shared machine are noisy; quote them as such.

Run:  ``.venv/bin/python benchmarks/bench_pose.py --steps 1500``  (``--help`` for sizes).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np
import torch

from codesign.data.frames import make_frames
from codesign.data.procedural import make_can
from codesign.data.synth import render_views
from codesign.data.types import Frame
from codesign.fields.nerf_mlp import NerfMLP
from codesign.geometry.align import pose_errors
from codesign.geometry.lie import se3_exp
from codesign.io import atomic_write_text
from codesign.optim.train import train_field
from codesign.pose import (
    CoarseToFine,
    PoseRefiner,
    heldout_psnr,
    init_test_poses,
    pose_metrics,
    refine_object_pose,
    test_time_optimize,
)

RESULTS = Path(__file__).resolve().parent / "results"


def _args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--parts", default="true,joint,noc2f", help="comma list of true, joint, noc2f")
    p.add_argument("--views", type=int, default=20)
    p.add_argument("--heldout", type=int, default=4)
    p.add_argument("--res", type=int, default=40, help="image width = height (pixels)")
    p.add_argument("--distance", type=float, default=0.3)
    p.add_argument("--noise", type=float, default=0.15, help="BARF se(3) noise std (rotation rad; translation scaled)")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--width", type=int, default=64, help="NerfMLP width")
    p.add_argument("--layers", type=int, default=4, help="NerfMLP depth")
    p.add_argument("--lr", type=float, default=2e-3, help="field learning rate (decays 10x)")
    p.add_argument("--pose-lr", type=float, default=1e-3,
                   help="pose learning rate (BARF's 1e-3; translation in units of --distance; decays 10x with the field's)")
    p.add_argument("--tto-steps", type=int, default=100, help="test-time pose optimisation steps per held-out set")
    p.add_argument("--obj-frames", type=int, default=4)
    p.add_argument("--obj-rot", type=float, default=5.0, help="object-pose rotation noise (deg, about a random axis)")
    p.add_argument("--obj-trans", type=float, default=0.01, help="object-pose translation noise (m, random direction)")
    p.add_argument("--obj-steps", type=int, default=150)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: leave torch's default)")
    return p.parse_args(argv)


def _scene(a):
    mesh = make_can()
    ds = render_views(mesh, count=a.views + a.heldout, resolution=(a.res, a.res), distance=a.distance, seed=a.seed)
    every = max(1, (a.views + a.heldout) // max(a.heldout, 1))
    test_idx = [i for i in range(len(ds)) if i % every == every - 1][: a.heldout]
    train_idx = [i for i in range(len(ds)) if i not in test_idx]
    return mesh, ds.subset(train_idx), ds.subset(test_idx)


def _noisy(c2w: torch.Tensor, a) -> torch.Tensor:
    g = torch.Generator().manual_seed(a.seed + 1)
    n = c2w.shape[0]
    sig_t = a.noise * a.distance / 4.0
    xi = torch.cat([torch.randn(n, 3, generator=g) * sig_t, torch.randn(n, 3, generator=g) * a.noise], -1)
    return c2w @ se3_exp(xi.to(c2w.dtype))


def _field(ds, a, c2f: bool) -> NerfMLP:
    torch.manual_seed(a.seed)
    return NerfMLP(aabb=ds.aabb, width=a.width, n_layers=a.layers, skips=(a.layers // 2 - 1,) if a.layers > 2 else (),
                   feature_dim=a.width, color_width=a.width // 2, c2f=c2f)


def _object_size(mesh) -> float:
    """The object's size: diagonal of the mesh's tight bounding box (0.14 m for the can)."""
    return float(np.linalg.norm(np.asarray(mesh.extents, dtype=np.float64)))


def _train(ds, a, *, refiner=None, c2f=True):
    field = _field(ds, a, c2f)
    cbs = [CoarseToFine(field)] if c2f else []
    kw = {}
    if refiner is not None:
        kw = dict(ray_transform=refiner, extra_param_groups=[refiner.param_group(a.pose_lr)])
    t0 = time.perf_counter()
    res = train_field(field, ds, steps=a.steps, batch_rays=a.batch, n_samples=a.samples, lr=a.lr, callbacks=cbs,
                      progress=False, seed=a.seed, **kw)
    return field, res, time.perf_counter() - t0


def _render_kw(res) -> dict:
    kw = dict(res.render_kwargs)
    kw.pop("ndc", None)
    return kw


def part_true(a, mesh, train, test) -> dict:
    field, res, secs = _train(train, a)
    kw = _render_kw(res)
    psnr = heldout_psnr(field, test, test.c2w, render_kw=kw)
    out = {"part": "true", "train_seconds": secs, "steps": res.steps, "train_psnr_last_batch": res.psnr,
           "heldout_psnr_mean": sum(psnr) / len(psnr), "heldout_psnr": psnr}
    # Object-pose refinement in scene frames, with the field trained on true poses.
    frames = make_frames(mesh, train_backgrounds=["skimage:coffee", "skimage:chelsea"], heldout_backgrounds=[],
                         per_background=max(1, a.obj_frames // 2), resolution=(a.res * 2, a.res * 2),
                         distance=(0.3, 0.4), seed=a.seed).train[: a.obj_frames]
    g = torch.Generator().manual_seed(a.seed + 7)
    rot0, tr0, rot1, tr1 = [], [], [], []
    centre = 0.5 * (train.aabb[0] + train.aabb[1])
    t0 = time.perf_counter()
    for f in frames:
        axis = torch.nn.functional.normalize(torch.randn(3, generator=g), dim=0)
        shift = torch.nn.functional.normalize(torch.randn(3, generator=g), dim=0) * a.obj_trans
        # Noise about the object's centre (in object axes): turn by obj_rot deg, shift by obj_trans m.
        xi = torch.cat([shift, axis * math.radians(a.obj_rot)])
        E = se3_exp(xi)
        P = torch.eye(4)
        P[:3, 3] = centre
        start = f.obj2cam @ P @ E @ torch.linalg.inv(P)
        noisy = Frame(background=f.background, K=f.K, obj2cam=start, mask=f.mask, image=f.image, name=f.name)
        refined = refine_object_pose(field, noisy, steps=a.obj_steps, aabb=train.aabb, n_samples=a.samples)
        for T, r_list, t_list in ((start, rot0, tr0), (refined, rot1, tr1)):
            r, t = pose_errors(T[None].double(), f.obj2cam[None].double())
            r_list.append(float(r))
            t_list.append(float(t))
    out["object_pose"] = {
        "frames": len(frames), "noise_deg": a.obj_rot, "noise_m": a.obj_trans,
        "rot_deg_before": rot0, "rot_deg_after": rot1, "trans_m_before": tr0, "trans_m_after": tr1,
        "rot_deg_after_mean": sum(rot1) / len(rot1), "trans_m_after_mean": sum(tr1) / len(tr1),
        "seconds": time.perf_counter() - t0,
    }
    return out


def part_joint(a, mesh, train, test, *, c2f: bool) -> dict:
    noisy = _noisy(train.c2w, a)
    ds = train.subset(list(range(len(train))))
    ds.c2w = noisy
    size = _object_size(mesh)
    before = pose_metrics(noisy, train.c2w, object_size=size)
    centre = 0.5 * (train.aabb[0] + train.aabb[1])
    refiner = PoseRefiner(len(ds), mode="camera", poses=noisy, pivot=centre, translation_scale=a.distance)
    field, res, secs = _train(ds, a, refiner=refiner, c2f=c2f)
    refined = refiner.corrected_poses().detach()
    after = pose_metrics(refined, train.c2w, object_size=size)
    kw = _render_kw(res)
    init = init_test_poses(refined, train.c2w, test.c2w)
    psnr_init = heldout_psnr(field, test, init, render_kw=kw)
    tto_kw = {k: kw[k] for k in ("near", "far", "aabb", "n_samples")}
    opt = test_time_optimize(field, test, init, steps=a.tto_steps, lr=1e-3, lr_end=1e-4, render_kw=tto_kw, seed=a.seed,
                             pivot=centre, translation_scale=a.distance)
    psnr = heldout_psnr(field, test, opt, render_kw=kw)
    return {
        "part": "joint" if c2f else "noc2f", "c2f": c2f, "train_seconds": secs, "steps": res.steps,
        "object_size_m": size, "noise": a.noise, "noise_trans_m": a.noise * a.distance / 4.0,
        "before": before.as_dict(), "after": after.as_dict(),
        "heldout_psnr_at_aligned_init_mean": sum(psnr_init) / len(psnr_init),
        "heldout_psnr_mean": sum(psnr) / len(psnr), "heldout_psnr": psnr,
    }


def main(argv=None) -> int:
    a = _args(argv)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    RESULTS.mkdir(parents=True, exist_ok=True)
    mesh, train, test = _scene(a)
    print(f"scene: {len(train)} train + {len(test)} held-out views at {a.res}px, object size "
          f"{_object_size(mesh):.4f} m; steps {a.steps}, batch {a.batch}, samples {a.samples}", flush=True)
    parts = [p.strip() for p in a.parts.split(",") if p.strip()]
    for part in parts:
        if part == "true":
            out = part_true(a, mesh, train, test)
        elif part == "joint":
            out = part_joint(a, mesh, train, test, c2f=True)
        elif part == "noc2f":
            out = part_joint(a, mesh, train, test, c2f=False)
        else:
            print(f"unknown part {part!r}; use true, joint, noc2f", file=sys.stderr)
            return 2
        out["args"] = vars(a)
        atomic_write_text(RESULTS / f"pose_{part}.json", json.dumps(out, indent=2))
        print(json.dumps({k: v for k, v in out.items() if k != "args"}, indent=2), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
