"""``codesign train DATA --refine-poses`` on a capture whose poses are exact: how far the refinement moves them.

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


def _codesign(args: list[str], threads: int) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", "from codesign.cli import entry; entry()", *args]
    res = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS=str(threads)), capture_output=True, text=True)
    if res.returncode != 0:
        sys.stderr.write(res.stderr[-3000:])
        raise SystemExit(f"codesign {' '.join(args[:2])} failed ({res.returncode})")
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for the capture and the runs")
    ap.add_argument("--scene", type=Path, default=REPO / "scenes" / "default.toml")
    ap.add_argument("--views", type=int, default=40, help="views of the synthesised capture")
    ap.add_argument("--steps", type=int, default=300, help="train.refine_poses_steps")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--set", dest="sets", action="append", default=[], help="extra --set KEY=VALUE for the runs")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    from codesign.bench import git_commit, machine_info

    capture = args.work / "capture"
    _codesign(["synth", str(args.scene), "--out", str(capture), "--force", "-q", "--set", f"views.count={args.views}",
               "--set", "views.heldout_every=8"], args.threads)
    data = capture / "views" / "transforms.json"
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
        print(f"seed {seed}: exact poses moved {row['mean_correction_deg']:.3f} deg mean, "
              f"{row['max_correction_deg']:.3f} max (drift of the whole set taken out: {row['frame_drift_deg']:.3f} deg, "
              f"scale {row['frame_drift_scale']:.4f}); {wall:.0f} s", flush=True)
        runs.append(row)
    result = {"benchmark": "refine_exact", "command": "python " + " ".join([str(Path(sys.argv[0]))] + sys.argv[1:]),
              "commit": git_commit(), "machine": machine_info(), "views": args.views, "steps": args.steps,
              "sets": args.sets, "goal_deg": 0.05, "runs": runs,
              "mean_correction_deg": sum(r["mean_correction_deg"] for r in runs) / len(runs)}
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
