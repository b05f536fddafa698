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
def test_codesign_bench_resolution_quick_runs_to_the_end(tmp_path: Path, monkeypatch):
    # The quick command line with a 1 s base field in place of its 8 s one (the script's own --train-seconds):
    # the same script, sizes, estimators and files, run to the end by `codesign bench`.
    script, what, quick, kind = BENCHMARKS["resolution"]
    monkeypatch.setitem(BENCHMARKS, "resolution", (script, what, [*quick, "--train-seconds", "1"], kind))
    written = run(["resolution"], out=tmp_path, quick=True)
    assert [p.name for p in written] == ["resolution.json"]
    doc = json.loads((tmp_path / "resolution.json").read_text())
    rows = doc["rows"] if "rows" in doc else doc["result"]["rows"]
    assert {r["size"] for r in rows} == {"128x128", "320x320", "640x480"}
    assert all(r["step_s"] > 0 for r in rows)
    assert (tmp_path / "resolution.md").is_file()


# Runs each script only as far as its argument parsing (argparse exits 2 on an unknown option), every script in a
# process of its own: forked from one interpreter that imported torch once (not eleven fresh interpreters).
_PARSE_ONLY = """
import argparse, json, os, runpy, sys, traceback
import numpy, torch  # noqa: F401  (imported once, before the forks)
jobs, result_path = json.loads(sys.argv[1]), sys.argv[2]
orig = argparse.ArgumentParser.parse_args
def parse(self, args=None, namespace=None):
    orig(self, args, namespace)
    raise SystemExit(0)
argparse.ArgumentParser.parse_args = parse
results = {}
for name, script, argv in jobs:
    err_path = result_path + "." + name + ".err"
    pid = os.fork()
    if pid == 0:
        fd = os.open(err_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(fd, 2)
        os.dup2(fd, 1)
        sys.argv = [script, *argv]
        code = 1
        try:
            runpy.run_path(script, run_name="__main__")
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except BaseException:
            traceback.print_exc()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    _, status = os.waitpid(pid, 0)
    with open(err_path) as f:
        results[name] = {"returncode": os.waitstatus_to_exitcode(status), "stderr": f.read()}
with open(result_path, "w") as f:
    json.dump(results, f)
"""


@pytest.fixture(scope="module")
def parsed_command_lines(tmp_path_factory) -> dict:
    """Every benchmark script run on `--out PATH` plus its quick settings, up to its argument parsing:
    name -> returncode and stderr."""
    import subprocess

    tmp = tmp_path_factory.mktemp("bench_args")
    jobs = [(name, str(_DIR / script), ["--out", str(tmp / "x"), *quick])
            for name, (script, _, quick, _kind) in sorted(BENCHMARKS.items())]
    result = tmp / "results.json"
    res = subprocess.run([sys.executable, "-c", _PARSE_ONLY, json.dumps(jobs), str(result)], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(result.read_text())


@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_every_benchmark_takes_the_command_line_codesign_bench_builds(name: str, parsed_command_lines):
    """Each script parses `--out PATH` plus its quick settings (a typo'd or missing option ends `codesign bench`
    for every benchmark after it: pose had no --out, sfm no --quick)."""
    res = parsed_command_lines[name]
    assert res["returncode"] == 0, res["stderr"][-800:]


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
