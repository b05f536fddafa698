"""Held-out PSNR against training time on a scene: the time to reach a PSNR, and the PSNR at the budget.

Usage::

    .venv/bin/python benchmarks/bench_train.py [--scene scenes/default.toml] [--seconds 180] [--seed 0]
        [--probe-every 15] [--target 28] [--kernel auto|eager/float32|...] [--out F.json]

It trains the scene's base field as ``codesign train`` does (the same views, split, box, resolution, settings
and MLP kernel choice) for ``--seconds`` of training. Every ``--probe-every`` training seconds, a probe renders
all held-out views (probe time is not training time) and scores their object PSNR as the final metric does,
but without the occupancy grid, which the callback cannot see (so a probe reads at most a little below the
final figure). ``time_to_target_s`` interpolates linearly between the two probes around ``--target`` dB. At the
end the trained field is scored exactly as ``codesign train`` scores it (``base.heldout.psnr``).

To compare with another checkout, run this file with that checkout first on ``PYTHONPATH``: one without the MLP
kernel choice trains in eager float32; one without ``codesign.optim.callbacks.ProbeCallback`` (added after 68773b1)
needs this file as it was at e965515, which carried its own probe (the before figures in
``benchmarks/figures/throughput.json`` ran it so).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

from codesign import base_field as bf
from codesign.bench import git_commit, machine_info
from codesign.config import REPO_ROOT
from codesign.evaluation import evaluate_views
from codesign.optim.callbacks import ProbeCallback
from codesign.optim.train import TrainHooks, TrainOutput, train_field
from codesign.scene import load_scene, scene_views


def heldout_psnr(field, views, kw: dict):
    """A :class:`ProbeCallback` measure: object PSNR of every held-out view (``kw``: the render settings)."""

    def measure(s) -> dict:
        was = field.training
        field.eval()
        with torch.no_grad():
            psnr = evaluate_views(field, views, use_lpips=False, **kw)["mean"]["psnr_object"]
        field.train(was)
        print(f"  t={s.elapsed:6.1f}s step={s.step:6d} held-out object PSNR {psnr:.2f} dB", file=sys.stderr, flush=True)
        return {"psnr": psnr}

    return measure


def time_to(curve: list[dict], target: float) -> float | None:
    """Training seconds at which the probed PSNR first reaches ``target`` (linear between probes), or None."""
    for a, b in zip(curve, curve[1:]):
        if b["psnr"] >= target > a["psnr"]:
            return a["elapsed"] + (target - a["psnr"]) / (b["psnr"] - a["psnr"]) * (b["elapsed"] - a["elapsed"])
    return curve[0]["elapsed"] if curve and curve[0]["psnr"] >= target else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, default=REPO_ROOT / "scenes" / "default.toml")
    ap.add_argument("--seconds", type=float, default=180.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--probe-every", type=float, default=15.0)
    ap.add_argument("--target", type=float, default=28.0)
    ap.add_argument("--kernel", default="auto", help="MLP kernel/precision (e.g. eager/float32), or auto")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    scene = load_scene(args.scene, {"scene": {"seed": args.seed}, "train": {"max_seconds": args.seconds}})
    tc = scene.cfg.train
    views = scene_views(scene)
    views, _ = bf.views_as_modelled(views, bf.resolve_scene_model(tc.scene_model, None), True)
    train_set, test_set = bf.split_views(views, scene.cfg.views.heldout_every)
    torch.manual_seed(args.seed)
    res = bf.finest_resolution(train_set, scene.aabb)
    field = bf.make_field(tc.field, scene.aabb, res, tc.density_levels)
    kernel = {"kernel": "eager", "precision": "float32", "reason": "this checkout has no MLP kernel choice"}
    if hasattr(bf, "choose_training_kernel"):
        if args.kernel != "auto":
            k, p = args.kernel.split("/")
            tc = dataclasses.replace(tc, mlp_kernel=k, mlp_precision=p)
        c = bf.choose_training_kernel(field, tc, announce=lambda m: print(m, file=sys.stderr))
        kernel = {"kernel": c.kernel, "precision": c.precision, "reason": c.reason}
    kw = bf.train_settings_from_config(tc, args.seed, False)
    probe_kw = dict(near=0.0, far=1e6, aabb=scene.aabb, n_samples=tc.rays(False)[1],
                    background=torch.as_tensor(train_set.background))
    probe = ProbeCallback(heldout_psnr(field, test_set, probe_kw), args.probe_every)
    t0 = time.perf_counter()
    tr = train_field(field, train_set, **kw, hooks=TrainHooks(callbacks=[probe]), output=TrainOutput(progress=False))
    wall = time.perf_counter() - t0
    field.eval().requires_grad_(False)
    if hasattr(field, "mlp_kernel"):
        field.mlp_kernel, field.mlp_precision = "eager", "float32"
    final = evaluate_views(field, test_set, supersample=tc.eval_supersample, **tr.render_kwargs)["mean"]
    blob = {
        "command": " ".join(["benchmarks/bench_train.py", *sys.argv[1:]]), "commit": git_commit(),
        "machine_info": machine_info(), "scene": str(args.scene), "seed": args.seed, "seconds": args.seconds,
        "mlp": kernel, "steps": tr.steps, "train_s": tr.elapsed, "wall_s": wall,
        "samples_per_s": tr.samples_per_s, "target_dB": args.target,
        "time_to_target_s": time_to(probe.curve, args.target),
        "heldout_psnr": final["psnr_object"], "heldout_psnr_full": final["psnr_full"], "curve": probe.curve,
    }
    tt = blob["time_to_target_s"]
    print(f"{kernel['kernel']}/{kernel['precision']}: {tr.steps} steps in {tr.elapsed:.0f} s, held-out object PSNR "
          f"{final['psnr_object']:.2f} dB; {args.target:g} dB after "
          + (f"{tt:.0f} s" if tt is not None else "never") + " of training")
    if args.out is not None:
        from codesign.io import atomic_write_json

        atomic_write_json(args.out, blob)
    print(json.dumps(blob, indent=1))


if __name__ == "__main__":
    main()
