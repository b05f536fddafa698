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
