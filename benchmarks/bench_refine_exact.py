"""``codesign train DATA --refine-poses`` on a capture whose poses are exact: how far the refinement moves them.

With ``--noise-deg S`` the training cameras are first turned about the object's centre by a random rotation of
S deg rms per axis (the held-out ones stay exact), and each run reports its cameras' error against the exact
poses before and after refinement (after the similarity that best aligns them, as BARF scores).

A capture synthesised here (``codesign synth`` of a scene file: views with exact poses and masks, every 8th
held out) is trained with ``--refine-poses`` for each ``--seed``, and the refined training cameras are compared
with the exact ones (``metrics.json``'s ``pose.*``: the corrections after the drift of the whole camera set is
taken out, and that drift). Issue 21 asks that refining exact poses leave them within 0.05 deg. Every run's
command is in the result file; ``--set`` passes through (e.g. ``--set train.refine_poses_lr=1e-3``).

Usage:
    .venv/bin/python benchmarks/bench_refine_exact.py --work /tmp/exact --views 40 --steps 300 --seeds 0 1 2 \
        --out benchmarks/figures/refine_exact.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

HELDOUT_EVERY = 8  # the synthesised capture's hold-out, as codesign train reads it back


def _codesign(args: list[str], threads: int) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", "from codesign.cli import entry; entry()", *args]
    res = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS=str(threads)), capture_output=True, text=True)
    if res.returncode != 0:
        sys.stderr.write(res.stderr[-3000:])
        raise SystemExit(f"codesign {' '.join(args[:2])} failed ({res.returncode})")
    return res


def _perturbed(data: Path, noise_deg: float, seed: int = 0):
    """A copy of the capture with its training cameras turned about the box centre; returns it and the exact poses."""
    import math

    import torch

    from codesign.base_field import split_indices
    from codesign.data.blender import load_transforms
    from codesign.geometry.lie import so3_exp

    meta = json.loads(data.read_text())
    ds = load_transforms(data)
    centre = ds.aabb.double().mean(0)
    g = torch.Generator().manual_seed(seed)
    for i in split_indices(len(meta["frames"]), HELDOUT_EVERY)[0]:  # the held-out views stay exact
        frame = meta["frames"][i]
        R = so3_exp(torch.randn(3, generator=g, dtype=torch.float64) * math.radians(noise_deg))
        T = torch.tensor(frame["transform_matrix"], dtype=torch.float64)
        T[:3, :3] = R @ T[:3, :3]
        T[:3, 3] = R @ (T[:3, 3] - centre) + centre
        frame["transform_matrix"] = T.tolist()
    out = data.with_name("transforms_noisy.json")
    out.write_text(json.dumps(meta, indent=2) + "\n")
    return out, ds.c2w.double()


def _errors(noisy: Path, refined: Path, exact) -> dict:
    """Mean rotation error (deg) of the training cameras against the exact poses, before and after refinement."""
    from codesign.base_field import split_indices
    from codesign.data.blender import load_transforms
    from codesign.geometry.align import align_cameras, pose_errors

    train = split_indices(exact.shape[0], HELDOUT_EVERY)[0]
    out = {}
    for key, path in (("before", noisy), ("after", refined)):
        c2w = load_transforms(path).c2w.double()[train]
        aligned, _ = align_cameras(c2w, exact[train])
        rot, dist = pose_errors(aligned, exact[train])
        out[f"rot_{key}_deg"], out[f"trans_{key}"] = float(rot.mean()), float(dist.mean())
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for the capture and the runs")
    ap.add_argument("--scene", type=Path, default=REPO / "scenes" / "default.toml")
    ap.add_argument("--views", type=int, default=40, help="views of the synthesised capture")
    ap.add_argument("--steps", type=int, default=300, help="train.refine_poses_steps")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--noise-deg", type=float, default=0.0, help="turn the training cameras by this rms per axis")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="extra --set KEY=VALUE for the runs")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    from codesign.bench import git_commit, machine_info

    capture = args.work / "capture"
    _codesign(["synth", str(args.scene), "--out", str(capture), "--force", "-q", "--set", f"views.count={args.views}",
               "--set", f"views.heldout_every={HELDOUT_EVERY}"], args.threads)
    data = capture / "views" / "transforms.json"
    exact = None
    if args.noise_deg > 0:
        data, exact = _perturbed(data, args.noise_deg)
    runs = []
    for seed in args.seeds:
        run = args.work / f"run_seed{seed}"
        cmd = ["train", str(data), "--refine-poses", "--steps", "2", "--max-seconds", "0", "--seed", str(seed),
               "--set", f"train.refine_poses_steps={args.steps}", *[x for s in args.sets for x in ("--set", s)],
               "--out", str(run), "--force", "--no-video", "-q"]
        t0 = time.perf_counter()
        _codesign(cmd, args.threads)
        wall = time.perf_counter() - t0
        pose = json.loads((run / "metrics.json").read_text())["pose"]
        row = {"seed": seed, "command": "codesign " + " ".join(cmd), "wall_s": wall,
               **{k: pose[k] for k in ("mean_correction_deg", "max_correction_deg", "mean_correction_m",
                                       "frame_drift_deg", "frame_drift_scale")},
               "open_cameras": len(pose["open_cameras"])}
        if exact is not None:
            row.update(_errors(data, Path(pose["transforms"]), exact))
        print(f"seed {seed}: the cameras moved {row['mean_correction_deg']:.3f} deg mean, "
              f"{row['max_correction_deg']:.3f} max (drift of the whole set taken out: {row['frame_drift_deg']:.3f} deg, "
              f"scale {row['frame_drift_scale']:.4f}); {wall:.0f} s"
              + (f"; error against the exact poses {row['rot_before_deg']:.3f} -> {row['rot_after_deg']:.3f} deg"
                 if exact is not None else ""), flush=True)
        runs.append(row)
    result = {"benchmark": "refine_exact", "command": "python " + " ".join([str(Path(sys.argv[0]))] + sys.argv[1:]),
              "commit": git_commit(), "machine": machine_info(), "views": args.views, "steps": args.steps,
              "sets": args.sets, "noise_deg": args.noise_deg, "goal_deg": 0.05, "runs": runs,
              "mean_correction_deg": sum(r["mean_correction_deg"] for r in runs) / len(runs)}
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
