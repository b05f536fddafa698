"""Where a training step's time goes: one base-field training, profiled at steady state, by phase.

Usage::

    .venv/bin/python benchmarks/bench_step.py [--scene scenes/default.toml] [--warm 400] [--steps 30]
        [--kernel auto|eager/float32|compiled/bfloat16|...] [--render fused|torch] [--out F.json]

It trains the scene's fast field as ``codesign train`` does (same views, box, settings). After ``--warm`` steps,
when the occupancy grid has carved the empty space, it times ``--steps`` steps without the profiler and then
profiles as many again. Phases come from the ``record_function`` regions of ``train_field`` and the renderer:

* ``occupancy update``: the grid's EMA update (every 8 steps);
* ``positions``: sample positions and the occupancy query;
* ``density pass``: grid lookup and density MLP for every kept sample;
* ``colour pass``: colour MLP where the compositing weight matters;
* ``render, rest``: stratified bins, compositing, gathers and scatters around the passes;
* ``backward``: split by operator (grid lookup backward, MLP backward, the rest);
* ``optimizer``: Adam;
* ``step, rest``: batch drawing, losses and bookkeeping.

It prints the step's samples/s (field evaluations per second of step time) beside the field's own
forward+backward throughput on as many samples (``bench_fields``' measurement, same field, same kernel, same
process): the issue's goal is a step at >= 80 % of it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from codesign.base_field import (choose_training_kernel, finest_resolution, make_field, resolve_scene_model,
                                 split_views, train_settings_from_config, views_as_modelled)
from codesign.bench import git_commit, machine_info
from codesign.config import REPO_ROOT
from codesign.optim.train import TrainHooks, TrainOutput, train_field
from codesign.render.fused import fused_rendering
from codesign.scene import load_scene, scene_views

REGIONS = {"train.occupancy_update": "occupancy update", "render.positions": "positions",
           "render.density_pass": "density pass", "render.colour_pass": "colour pass",
           "train.backward": "backward", "train.optimizer": "optimizer"}
GRID_BWD = ("_GridLookupCppBackward", "GridLookupBackward")
MLP_BWD = ("_FusedMlpBackward", "CompiledFunctionBackward", "AddmmBackward0", "MmBackward0", "ReluBackward0",
           "ThresholdBackward0", "aten::mm", "aten::addmm", "aten::threshold_backward", "ToCopyBackward0")


class _Window:
    """A callback that times steps [warm, warm + n) and profiles steps [warm + n, warm + 2n)."""

    def __init__(self, warm: int, n: int) -> None:
        self.warm, self.n = warm, n
        self.times: list[float] = []
        self.samples: list[float] = []
        self.prof: profile | None = None
        self._t = 0.0
        self.profiled_s = 0.0

    def on_step(self, snap) -> None:
        s = snap.step + 1  # steps done
        now = time.perf_counter()
        if self.warm < s <= self.warm + self.n:
            self.times.append(now - self._t)
            self.samples.append(snap.extras["samples"])
        if s == self.warm + self.n:
            self.prof = profile(activities=[ProfilerActivity.CPU])
            self.prof.__enter__()
            self._p0 = time.perf_counter()
        if s == self.warm + 2 * self.n and self.prof is not None:
            self.prof.__exit__(None, None, None)
            self.profiled_s = time.perf_counter() - self._p0
        self._t = time.perf_counter()


def _phases(prof: profile, n_steps: int, wall_s: float) -> dict:
    events = prof.events()
    totals = {name: 0.0 for name in REGIONS.values()}
    render_total = 0.0
    bwd_split = {"grid lookup backward": 0.0, "MLP backward": 0.0, "other backward": 0.0}
    other_ops: dict[str, float] = {}
    for ev in events:
        if ev.name in REGIONS:
            totals[REGIONS[ev.name]] += ev.cpu_time_total
        elif ev.name == "train.render":
            render_total += ev.cpu_time_total
        parent, in_bwd, in_mlp = ev.cpu_parent, False, False
        while parent is not None:
            in_bwd |= parent.name == "train.backward"
            in_mlp |= any(parent.name.startswith(m) for m in MLP_BWD)
            parent = parent.cpu_parent
        if not in_bwd or ev.name in REGIONS:
            continue
        if ev.name.startswith(GRID_BWD):
            bwd_split["grid lookup backward"] += ev.self_cpu_time_total
        elif in_mlp or any(ev.name.startswith(m) for m in MLP_BWD):
            bwd_split["MLP backward"] += ev.self_cpu_time_total
        else:
            bwd_split["other backward"] += ev.self_cpu_time_total
            other_ops[ev.name] = other_ops.get(ev.name, 0.0) + ev.self_cpu_time_total
    inner = totals["positions"] + totals["density pass"] + totals["colour pass"]
    rows = {k: totals[k] for k in ("occupancy update", "positions", "density pass", "colour pass")}
    rows["render, rest"] = max(render_total - inner, 0.0)
    rows.update(bwd_split)
    rows["optimizer"] = totals["optimizer"]
    wall_us = wall_s * 1e6
    rows["step, rest"] = max(wall_us - sum(rows.values()), 0.0)
    out = {k: {"ms_per_step": v / 1e3 / n_steps, "pct": 100 * v / wall_us} for k, v in rows.items()}
    top = sorted(other_ops.items(), key=lambda kv: -kv[1])[:10]
    return out, {k: v / 1e3 / n_steps for k, v in top}


def _field_throughput(field, n: int, repeats: int = 15) -> float:
    """Forward+backward samples/s of the field alone on ``n`` samples in its box (bench_fields' measurement)."""
    gen = torch.Generator().manual_seed(0)
    lo, hi = field.aabb[0], field.aabb[1]
    x = lo + (hi - lo) * torch.rand(n, 3, generator=gen)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1)
    was = field.training
    field.train()
    ts = []
    for i in range(repeats + 1):
        field.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        s, c = field(x, d)
        (s.sum() + c.sum()).backward()
        if i:
            ts.append(time.perf_counter() - t0)
    field.zero_grad(set_to_none=True)
    field.train(was)
    return n / statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, default=REPO_ROOT / "scenes" / "default.toml")
    ap.add_argument("--warm", type=int, default=400, help="steps before the measured window")
    ap.add_argument("--steps", type=int, default=30, help="steps timed, then as many profiled")
    ap.add_argument("--kernel", default="auto", help="MLP kernel/precision, e.g. eager/float32, or auto")
    ap.add_argument("--render", choices=("fused", "torch"), default="fused",
                    help="the renderer's C++ path where it applies (fused, the default) or the pure-PyTorch one")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--ops", type=int, default=0, help="also print the profiled window's top N operators")
    args = ap.parse_args()
    scene = load_scene(args.scene)
    views = scene_views(scene)
    views, _ = views_as_modelled(views, resolve_scene_model(scene.cfg.train.scene_model, None), True)
    train_set, _ = split_views(views, scene.cfg.views.heldout_every)
    torch.manual_seed(args.seed)
    field = make_field("fast", scene.aabb, finest_resolution(train_set, scene.aabb), scene.cfg.train.density_levels)
    tc = scene.cfg.train
    if args.kernel == "auto":
        tc = dataclasses.replace(tc, max_seconds=180.0, steps=0)  # a training long enough to measure for
    else:
        k, p = args.kernel.split("/")
        tc = dataclasses.replace(tc, mlp_kernel=k, mlp_precision=p)
    choice = choose_training_kernel(field, tc, announce=lambda m: print(m, file=sys.stderr))
    kw = train_settings_from_config(scene.cfg.train, args.seed, False)
    kw["schedule"] = dataclasses.replace(kw["schedule"], steps=args.warm + 2 * args.steps, max_seconds=None)
    win = _Window(args.warm, args.steps)
    with fused_rendering(args.render == "fused"):
        train_field(field, train_set, **kw, hooks=TrainHooks(callbacks=[win]), output=TrainOutput(progress=False))
    step_s = statistics.median(win.times)
    per_step = statistics.mean(win.samples)  # field evaluations per step in the timed window
    field_sps = _field_throughput(field, int(per_step))
    phases, other_bwd = _phases(win.prof, args.steps, win.profiled_s)
    blob = {
        "command": " ".join(["benchmarks/bench_step.py", *sys.argv[1:]]), "commit": git_commit(),
        "machine_info": machine_info(), "scene": str(args.scene), "warm_steps": args.warm, "steps": args.steps,
        "mlp_kernel": choice.kernel, "mlp_precision": choice.precision, "kernel_choice": choice.reason,
        "render": args.render,
        "step_ms": 1e3 * step_s, "profiled_step_ms": 1e3 * win.profiled_s / args.steps,
        "samples_per_step": per_step, "step_samples_per_s": per_step / step_s,
        "field_samples_per_s": field_sps, "step_vs_field": per_step / step_s / field_sps,
        "phases": phases, "other_backward_top_ops_ms_per_step": other_bwd,
    }
    print(f"{choice.kernel}/{choice.precision}: step {blob['step_ms']:.1f} ms ({blob['profiled_step_ms']:.1f} profiled), "
          f"{per_step:.0f} samples/step -> {blob['step_samples_per_s']:.3g} samples/s; the field alone "
          f"{field_sps:.3g} samples/s: step at {100 * blob['step_vs_field']:.0f} %\n")
    print("| phase | ms/step | % of step |\n|---|---|---|")
    for k, v in phases.items():
        print(f"| {k} | {v['ms_per_step']:.1f} | {v['pct']:.0f} |")
    print("\nother backward, by operator (ms/step): " + ", ".join(f"{k} {v:.1f}" for k, v in other_bwd.items()))
    if args.ops:
        print(win.prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.ops))
    if args.out is not None:
        from codesign.io import atomic_write_json

        atomic_write_json(args.out, blob)
    print("\n" + json.dumps(blob, indent=1))


if __name__ == "__main__":
    main()
