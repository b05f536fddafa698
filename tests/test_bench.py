"""`codesign bench` runs its benchmarks to the end: each script accepts the command line `codesign bench`
builds for it (`--out PATH` plus its quick settings), and a cheap one runs for real and writes its files."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from codesign.bench import BENCHMARKS, _DIR, run


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", _DIR / BENCHMARKS[name][0])
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_pose_takes_the_out_path_codesign_bench_passes(tmp_path: Path):
    """`codesign bench` stopped at the pose benchmark: it passes --out to every script and bench_pose had none."""
    mod = _script("pose")
    args = mod._args(["--out", str(tmp_path / "pose.json"), *BENCHMARKS["pose"][2]])
    assert args.out == tmp_path / "pose.json"


@pytest.mark.slow
def test_codesign_bench_resolution_quick_runs_to_the_end(tmp_path: Path):
    written = run(["resolution"], out=tmp_path, quick=True)
    assert [p.name for p in written] == ["resolution.json"]
    doc = json.loads((tmp_path / "resolution.json").read_text())
    rows = doc["rows"] if "rows" in doc else doc["result"]["rows"]
    assert {r["size"] for r in rows} == {"128x128", "320x320", "640x480"}
    assert all(r["step_s"] > 0 for r in rows)
    assert (tmp_path / "resolution.md").is_file()


@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_every_benchmark_takes_the_command_line_codesign_bench_builds(name: str, tmp_path: Path):
    """Each script parses `--out PATH` plus its quick settings (a typo'd or missing option ends `codesign bench`
    for every benchmark after it: pose had no --out, sfm no --quick)."""
    import subprocess

    script, _, quick, _kind = BENCHMARKS[name]
    # Run the script only as far as its argument parsing (argparse exits 2 on an unknown option).
    code = ("import runpy, sys, argparse\n"
            "orig = argparse.ArgumentParser.parse_args\n"
            "def parse(self, args=None, namespace=None):\n"
            "    ns = orig(self, args, namespace)\n"
            "    raise SystemExit(0)\n"
            "argparse.ArgumentParser.parse_args = parse\n"
            f"sys.argv = [{str(_DIR / script)!r}, '--out', {str(tmp_path / 'x')!r}, *{quick!r}]\n"
            f"runpy.run_path({str(_DIR / script)!r}, run_name='__main__')\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-800:]


def test_machine_info_tells_two_machines_apart(monkeypatch, tmp_path: Path):
    """Every `codesign bench` result records the CPU's vector extensions (bf16 units decide the fast MLP path),
    the BLAS, oneDNN and torch build: read from /proc/cpuinfo, not assumed."""
    import codesign.bench as bench

    info = bench.machine_info()
    for key in ("cpu", "cpu_flags", "threads", "torch", "torch_cpu_capability", "blas", "mkldnn"):
        assert key in info
    fake = tmp_path / "cpuinfo"
    fake.write_text("model name\t: Some EPYC\nflags\t\t: fpu sse2 avx avx2 fma\n")
    real_path = bench.Path

    monkeypatch.setattr(bench, "Path", lambda p, *a: real_path(fake) if str(p) == "/proc/cpuinfo" else real_path(p, *a))
    assert bench.cpu_flags() == ["avx", "avx2", "fma"]  # AVX2 only: no avx512_bf16 / amx
    assert bench.cpu_model() == "Some EPYC"
