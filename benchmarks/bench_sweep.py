"""A 4-trial sweep on Ray against the same four ``codesign optimize`` runs one after another.

    python benchmarks/bench_sweep.py [--lams 0.01 0.1] [--seeds 0 1] [--train-steps 1500] [--quick]
                                     [--work DIR] [--out FILE]

The default scene (``scenes/default.toml``) with a step budget for the base field (``train.steps``, no time
budget, so that a run is the same run wherever it runs) and without the Mitsuba cross-check (drjit's threads do
not follow a trial's CPUs), two ``optimize.lam`` values x two seeds:

* sequential: ``codesign optimize SCENE --seed S --set optimize.lam=L`` four times, one after another, each
  training its own base field, with the machine's default threads;
* ``codesign sweep`` with ``--max-concurrent 1`` (a trial gets every CPU) and ``--max-concurrent 2`` (half of
  them each), each from a fresh folder: Ray started in the process, the base field trained once per seed.

Reported: wall time of each (and the speed-up over sequential), Ray's start-up time, the number of base fields
each sweep trained, Ray's overhead per trial (from its inputs being ready to its task starting, plus from its
end to the driver holding its result: ``summary.json``'s ``timing.overhead_s``), and whether each trial's
metrics.json equals the sequential run's with the same overrides and seed: every numeric key (lists element by
element) but ``timing.*`` and the throughput figures (``*_per_s``), to float noise (``--rtol``/``--atol``).
Trials on fewer threads than the sequential runs sum in another order, and their figures drift further than
float noise (0.4 % in ΔE2000 in a --quick run here): so the first trial is also run once more as ``codesign optimize`` with
``OMP_NUM_THREADS`` set to the 2-at-once sweep's threads per trial, and compared with that sweep's trial. ``--quick``: tiny settings
(40 views at 64 px, 40 base steps, 5 co-design steps, one frame per photo), a check that it all runs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

QUICK = {"views": {"count": 40, "resolution": [64, 64], "supersample": 1}, "frames": {"per_background": 1},
         "optimize": {"steps": 5}}


def _cli(args: list[str], log: Path, **env_extra: str) -> tuple[float, int]:
    env = dict(os.environ, PYOPENGL_PLATFORM="egl", PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1", **env_extra)
    t0 = time.perf_counter()
    with log.open("w") as f:
        rc = subprocess.run([sys.executable, "-m", "codesign.cli", *args], cwd=REPO, env=env, stdout=f,
                            stderr=subprocess.STDOUT).returncode
    return time.perf_counter() - t0, rc


def _flat(node, prefix: str = "") -> dict:
    if isinstance(node, dict):
        out = {}
        for k, v in node.items():
            out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: node}


def _numbers(v):
    if isinstance(v, bool):
        return [float(v)]
    if isinstance(v, (int, float)):
        return [float(v)]
    if isinstance(v, list) and v and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        return [float(x) for x in v]
    return None


def compare(trial: dict, ref: dict, rtol: float, atol: float) -> dict:
    """Numeric keys of two metrics.json (but timing.* and *_per_s): the largest differences, and what fails."""
    a, b = _flat(trial), _flat(ref)
    skip = lambda k: k.startswith("timing.") or k.endswith("_per_s")  # noqa: E731
    worst, bad, missing, compared = 0.0, [], [], 0
    for k in sorted(set(a) | set(b)):
        if skip(k):
            continue
        va, vb = (_numbers(a[k]) if k in a else None), (_numbers(b[k]) if k in b else None)
        if va is None and vb is None:
            continue  # strings, nulls on both sides
        if va is None or vb is None or len(va) != len(vb):
            missing.append(k)
            continue
        compared += 1
        for x, y in zip(va, vb):
            d = abs(x - y)
            if not math.isfinite(d):
                bad.append(k)
                break
            worst = max(worst, d / max(abs(y), 1e-12) if abs(y) > atol else 0.0)
            if d > atol + rtol * abs(y):
                bad.append(k)
                break
    return {"keys_compared": compared, "equal": not bad and not missing, "differ": bad, "missing": missing,
            "max_rel_diff": worst}


def summarise_sweep(out: Path, conc: int, cpus: int, wall: float, seq_wall: float, seq_metrics: dict,
                    same_threads: tuple[str, dict] | None, rtol: float, atol: float) -> dict:
    """One sweep's figures from its folder: bases trained, overhead per trial, metrics against the sequential
    runs' (and, with ``same_threads`` = (trial id, metrics), that trial against a run on as many threads)."""
    summary = json.loads((out / "summary.json").read_text())
    meta = json.loads((out / "sweep.json").read_text())
    bases = sorted(p.name for p in (out / "bases").iterdir())
    trained = sum((out / "logs" / f"base-{b}.log").read_text().count(": ok in ") for b in bases)
    rows = []
    for e in summary:
        t = e.get("timing") or {}
        row = {"id": e["id"], "status": e["status"], "error": e["error"], "wall_s": t.get("wall_s"),
               "overhead_s": t.get("overhead_s"), "threads": t.get("threads"),
               "metrics": compare(e["metrics"] or {}, seq_metrics.get(e["id"], {}), rtol, atol)}
        if same_threads is not None and e["id"] == same_threads[0]:
            row["metrics_same_threads"] = compare(e["metrics"] or {}, same_threads[1], rtol, atol)
        rows.append(row)
    overheads = [r["overhead_s"] for r in rows if r["overhead_s"] is not None]
    return {
        "max_concurrent": conc, "cpus_per_trial": cpus, "wall_s": wall, "speedup_vs_sequential": seq_wall / wall,
        "ray_init_s": meta["ray"]["init_s"], "bases": len(bases), "bases_trained": trained,
        "overhead_per_trial_s": {"median": statistics.median(overheads) if overheads else None,
                                 "max": max(overheads) if overheads else None},
        "all_ok": all(r["status"] == "ok" for r in rows),
        "metrics_equal_sequential": all(r["metrics"]["equal"] for r in rows),
        "metrics_equal_same_threads": [r["metrics_same_threads"]["equal"] for r in rows if "metrics_same_threads" in r],
        "trials": rows,
    }


def print_table(seq_wall: float, n_seq: int, sweeps: dict) -> None:
    print("| run | wall s | speed-up | bases trained | Ray start s | overhead/trial s (median, max) | metrics = sequential |")
    print("| --- | ---: | ---: | ---: | ---: | --- | --- |")
    print(f"| 4 x codesign optimize, one after another | {seq_wall:.1f} | 1.00 | {n_seq} | – | – | – |")
    for name, s in sweeps.items():
        o = s["overhead_per_trial_s"]
        eq = "yes" if s["metrics_equal_sequential"] else "no (max rel. diff " + \
            f"{max(r['metrics']['max_rel_diff'] for r in s['trials']):.2g})"
        print(f"| codesign sweep, {s['max_concurrent']} at once ({s['cpus_per_trial']} CPUs each) | {s['wall_s']:.1f} | "
              f"{s['speedup_vs_sequential']:.2f} | {s['bases_trained']} | {s['ray_init_s']:.1f} | "
              f"{o['median']:.2f}, {o['max']:.2f} | {eq} |")
    for name, s in sweeps.items():
        for r in s["trials"]:
            m = r["metrics"]
            if not m["equal"]:
                print(f"  {name} {r['id']} ({r['threads']} threads): differ {m['differ'][:6]} missing {m['missing'][:6]}")
            if "metrics_same_threads" in r:
                same = r["metrics_same_threads"]
                print(f"  {name} {r['id']} against codesign optimize on {r['threads']} thread(s): "
                      + ("equal" if same["equal"] else f"differ {same['differ'][:6]} missing {same['missing'][:6]}")
                      + f" ({same['keys_compared']} keys, max rel. diff {same['max_rel_diff']:.2g})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, default=REPO / "scenes" / "default.toml")
    ap.add_argument("--lams", type=float, nargs=2, default=[0.01, 0.1])
    ap.add_argument("--seeds", type=int, nargs=2, default=[0, 1])
    ap.add_argument("--train-steps", type=int, default=1500, help="base-field steps (the default 120 s budget is ~1500 here)")
    ap.add_argument("--rtol", type=float, default=1e-4)
    ap.add_argument("--atol", type=float, default=1e-6)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--work", type=Path, default=None, help="where the run folders go (default: a temporary folder)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.quick:
        args.train_steps = min(args.train_steps, 40)

    import tomli_w

    from codesign.bench import cpu_model, git_commit
    from codesign.sweep import trial_id

    tmp = None
    if args.work is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_sweep_")
        args.work = Path(tmp.name)
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    ncpu = os.cpu_count() or 1

    # One scene file for all: the default scene with a step budget, no Mitsuba (and tiny sizes for --quick).
    tables = tomllib.loads(args.scene.read_text())
    settings = {"train": {"steps": args.train_steps, "max_seconds": 0.0}, "crosscheck": {"enabled": False}}
    for table, kv in [*settings.items(), *(QUICK.items() if args.quick else ())]:
        tables.setdefault(table, {}).update(kv)
    scene = work / "bench_scene.toml"
    scene.write_text(f"# {args.scene} for bench_sweep.py\n" + tomli_w.dumps(tables))
    combos = [(lam, seed) for seed in args.seeds for lam in args.lams]

    # 1. Four `codesign optimize` runs one after another.
    seq, seq_metrics = [], {}
    t_seq = time.perf_counter()
    for lam, seed in combos:
        tid = trial_id({"optimize.lam": lam}, seed)
        out = work / "sequential" / tid
        wall, rc = _cli(["optimize", str(scene), "--out", str(out), "--seed", str(seed),
                         "--set", f"optimize.lam={lam}", "--quiet"], work / f"sequential-{tid}.log")
        if rc != 0:
            raise SystemExit(f"codesign optimize failed (exit {rc}); see {work / f'sequential-{tid}.log'}")
        seq_metrics[tid] = json.loads((out / "metrics.json").read_text())
        seq.append({"id": tid, "lam": lam, "seed": seed, "wall_s": wall,
                    "train_s": seq_metrics[tid]["timing"]["train_s"], "total_s": seq_metrics[tid]["timing"]["total_s"]})
        print(f"sequential {tid}: {wall:.1f} s", flush=True)
    seq_wall = time.perf_counter() - t_seq
    # The first of them once more on the threads a trial of the 2-at-once sweep gets: what its metrics should equal.
    lam0, seed0 = combos[0]
    half = max(1, ncpu // 2)
    tid0 = trial_id({"optimize.lam": lam0}, seed0)
    ref_dir = work / f"sequential_threads{half}" / tid0
    _, rc = _cli(["optimize", str(scene), "--out", str(ref_dir), "--seed", str(seed0), "--set", f"optimize.lam={lam0}",
                  "--quiet"], work / f"sequential_threads{half}-{tid0}.log", OMP_NUM_THREADS=str(half))
    if rc != 0:
        raise SystemExit(f"codesign optimize failed (exit {rc}); see {work / f'sequential_threads{half}-{tid0}.log'}")
    ref_half = json.loads((ref_dir / "metrics.json").read_text())

    # 2. The same four as a sweep, one and two at a time.
    sweeps = {}
    for conc in (1, 2):
        cpus = max(1, ncpu // conc)
        sweep = work / f"sweep_c{conc}.toml"
        sweep.write_text(f'[sweep]\nscene = "bench_scene.toml"\nseeds = {list(args.seeds)}\ncpus_per_trial = {cpus}\n'
                         f'[grid]\n"optimize.lam" = {list(args.lams)}\n')
        out = work / f"sweep_c{conc}"
        wall, rc = _cli(["sweep", str(sweep), "--out", str(out), "--max-concurrent", str(conc), "--quiet"],
                        work / f"sweep_c{conc}.log")
        if rc != 0:
            raise SystemExit(f"codesign sweep failed (exit {rc}); see {work / f'sweep_c{conc}.log'}")
        same = (tid0, ref_half) if cpus == half and cpus != ncpu else None
        sweeps[f"concurrent_{conc}"] = summarise_sweep(out, conc, cpus, wall, seq_wall, seq_metrics, same,
                                                     args.rtol, args.atol)
        print(f"sweep, {conc} at once: {wall:.1f} s", flush=True)

    doc = {
        "benchmark": "sweep",
        "command": "python benchmarks/bench_sweep.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "commit": git_commit(), "machine": f"{cpu_model()}, {ncpu} cores", "quick": args.quick,
        "settings": {"scene": str(args.scene), "lams": args.lams, "seeds": args.seeds, "overrides": settings
                     | (QUICK if args.quick else {}), "rtol": args.rtol, "atol": args.atol},
        "sequential": {"wall_s": seq_wall, "runs": seq}, "sweeps": sweeps,
    }
    print()
    print_table(seq_wall, len(seq), sweeps)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(doc, indent=2) + "\n")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
