"""``codesign bench``: the named speed-against-error benchmarks.

Each benchmark is a script in ``benchmarks/`` (runnable on its own, ``--help`` lists its knobs) that prints a
Markdown table and writes JSON; this module runs the chosen ones in subprocesses (so one benchmark's threads
and memory never affect the next) and writes ``OUT/NAME.json`` and ``OUT/NAME.md``. Every JSON states its
machine, threads, torch version and seed; timings are medians of repeats; comparisons are ratios measured in
the same run.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from codesign.config import REPO_ROOT
from codesign.errors import InputError
from codesign.io import atomic_write_json, atomic_write_text

__all__ = ["BENCHMARKS", "describe", "run", "git_commit", "cpu_model"]

_DIR = REPO_ROOT / "benchmarks"

# name -> (script, what it measures, extra args for --quick, how the script takes its output path)
BENCHMARKS: dict[str, tuple[str, str, list[str], str]] = {
    "fields": ("bench_fields.py", "(g) fast-field samples/s fwd+bwd; lookup bytes/s vs gather/scatter-add; MLP GFLOP/s vs matmul",
               ["--n", "65536", "--repeats", "3", "--skip-torch"], "file"),
    "nerf": ("bench_nerf.py", "(a) vanilla vs fast field PSNR vs wall time; (b) samples per ray vs PSNR vs ms/image",
             ["--quick", "--seconds", "20", "--datasets", "default", "--sr-seconds", "10"], "dir"),
    "codesign": ("bench_codesign.py", "(c) cached geometry vs full re-render; (d) rays per step vs gradient cosine vs time; λ sweep",
                 ["--quick"], "file"),
    "mitsuba": ("bench_mitsuba.py", "(e) Mitsuba spp vs PSNR to a 1024-spp reference vs time; fidelity vs pyrender",
                ["--spp", "1", "4", "16", "--ref-spp", "256", "--repeats", "2", "--views", "2"], "file"),
    "blackbox": ("bench_blackbox.py", "(f) SPSA/NES gradient cosine vs number of queries", ["--queries", "20", "100", "400"], "file"),
    "pose": ("bench_pose.py", "pose refinement: BARF noise, with/without coarse-to-fine; object-pose refinement",
             ["--steps", "300", "suite", "--parts", "true,joint"], "file"),
    "backends": ("bench_backends.py", "NeRF perturbation vs texture optimised through Mitsuba: held-out IoU, ΔE2000, time",
                 ["--steps", "20", "--train-seconds", "40"], "file"),
    "resolution": ("bench_resolution.py", "co-design step time vs frame size (128², 320², 640x480), the object at the same pixel size",
                   ["--quick"], "file"),
    "sfm": ("bench_sfm.py", "photos → poses with pycolmap vs known cameras; NeRF PSNR on recovered vs true poses",
            ["--count", "16", "--res", "128", "--train-seconds", "0"], "file"),
    "scene": ("bench_scene.py", "a capture without masks (object on a table in a textured room, SfM poses): whole-scene held-out PSNR; object-only PSNR with automatic masks",
              ["--count", "24", "--res", "128", "--max-seconds", "20"], "file"),
    "step": ("bench_step.py", "one steady-state training step by phase (occupancy, density/colour passes, backward, optimiser); step vs field samples/s",
             ["--warm", "40", "--steps", "5", "--kernel", "eager/float32"], "file"),
    "train": ("bench_train.py", "held-out PSNR against training time on the default scene; time to 28 dB, PSNR at the budget",
              ["--seconds", "10", "--probe-every", "5", "--kernel", "eager/float32"], "file"),
    "sweep": ("bench_sweep.py", "codesign sweep on Ray (2 λ x 2 seeds) at 1 and 2 trials at once vs 4 codesign optimize runs in a row; bases, overhead, metrics equal",
              ["--quick"], "file"),
}


def git_commit() -> str:
    """The checkout's short commit hash ('' outside a git checkout): result files record what made them."""
    res = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return res.stdout.strip()


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), else what the platform module knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe() -> dict[str, str]:
    return {name: spec[1] for name, spec in BENCHMARKS.items()}


_VECTOR_FLAGS = ("avx", "avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")
"""The /proc/cpuinfo flags that decide which CPU kernels are fast (bf16 units: avx512_bf16, amx_bf16)."""


def cpu_flags() -> list[str]:
    """Which of :data:`_VECTOR_FLAGS` this CPU reports (Linux /proc/cpuinfo; [] elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                return [f for f in _VECTOR_FLAGS if f in have]
    except OSError:
        pass
    return []


def machine_info() -> dict:
    """What a benchmark figure depends on, so figures from two machines can be told apart: the CPU's model and
    vector extensions, the BLAS / oneDNN torch uses and the CPU kernels it dispatches to, threads, torch build."""
    import re

    import torch

    config = torch.__config__.show()
    blas = re.search(r"BLAS_INFO=([^,\s]+)", config)
    return {"machine": platform.machine(), "cpu": cpu_model(), "cpu_flags": cpu_flags(), "cpus": os.cpu_count(),
            "threads": torch.get_num_threads(), "torch": torch.__version__,
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "blas": blas.group(1) if blas else ("mkl" if torch.backends.mkl.is_available() else "unknown"),
            "mkldnn": bool(torch.backends.mkldnn.is_available()), "python": platform.python_version(),
            "platform": platform.platform()}


def _machine() -> dict:
    return machine_info()


def run(names: list[str], *, out: str | Path, quick: bool = False) -> list[Path]:
    """Run the named benchmarks (all when empty); returns the JSON files written."""
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        raise InputError(f"unknown benchmark {unknown[0]!r}; `codesign bench --list` names them")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name in names or list(BENCHMARKS):
        script, what, quick_args, out_kind = BENCHMARKS[name]
        path = _DIR / script
        if not path.exists():
            raise InputError(f"benchmark script {path} is missing from this checkout")
        with tempfile.TemporaryDirectory() as tmp:
            target = Path(tmp) / (f"{name}.json" if out_kind == "file" else "")
            cmd = [sys.executable, str(path), "--out", str(target)] + (quick_args if quick else [])
            print(f"[bench] {name}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO_ROOT)
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
                raise RuntimeError(f"benchmark {name} failed (exit {proc.returncode}): " + " | ".join(tail))
            if out_kind == "file":
                data = json.loads(target.read_text()) if target.exists() else {}
            else:
                data = {p.stem: json.loads(p.read_text()) for p in sorted(Path(tmp).glob("*.json"))}
        result = {"benchmark": name, "what": what, "command": " ".join(cmd[1:]), "wall_s": wall, "quick": quick,
                  "env": _machine(), "result": data, "stdout": proc.stdout[-20000:]}
        written.append(atomic_write_json(out / f"{name}.json", result))
        atomic_write_text(out / f"{name}.md", f"# {name}\n\n{what}\n\n`{result['command']}` ({wall:.0f} s)\n\n{proc.stdout}\n")
    return written
