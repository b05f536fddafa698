"""Summarise finished ``codesign optimize`` run folders into one small, committable result file.

    python scripts/summarize_runs.py runs/det_s0 runs/det_s1 --command "codesign optimize ..." \
        --out benchmarks/figures/tinydet_default_scene.json

Keeps the headline keys of each run's ``metrics.json`` (success rates, IoU, soft scores, Wilcoxon p, size of
the change, cross-check per light, timings) and records the command, the commit and the machine, so a figure
quoted in the README can be traced to the file it came from.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

KEEP = (
    "scene.name", "scene.estimator", "estimator.task", "heldout.frames",
    "heldout.before.success_rate", "heldout.after.success_rate", "heldout.before.iou", "heldout.after.iou",
    "heldout.before.mean_prob", "heldout.after.mean_prob", "heldout.wilcoxon_p",
    "change.delta_e2000.mean", "change.delta_e2000.median", "change.delta_e2000.p95", "change.delta_e2000.max",
    "base.heldout.psnr", "bake.psnr_vs_nerf", "bake.heldout.before.success_rate", "bake.heldout.after.success_rate",
    "crosscheck.transfer_ratio", "optimize.steps", "timing.optimize_s", "timing.total_s",
)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def summarize(run: Path) -> dict:
    m = _flatten(json.loads((run / "metrics.json").read_text()))
    row = {k: m[k] for k in KEEP if k in m}
    for k, v in m.items():
        if k.startswith("crosscheck.") and k.split(".")[-1] in ("success_rate", "iou") and ".mean." not in k:
            row[k] = v
    cfg = run / "config.toml"
    if cfg.exists():
        import tomllib

        row["seed"] = tomllib.loads(cfg.read_text()).get("scene", {}).get("seed")
    row["run"] = str(run)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--command", required=True, help="the command that made the runs (recorded as is)")
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args()
    from codesign.bench import cpu_model, git_commit

    commit = git_commit()
    doc = {
        "command": args.command,
        "commit": commit,
        "machine": f"{cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, no GPU",
        "runs": [summarize(r) for r in args.runs],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(args.out.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
