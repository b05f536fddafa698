"""Crash safety: a run killed at any moment leaves only whole files, and ``--resume`` finishes it.

* Unit level: :mod:`codesign.io` writes are atomic — a failure while writing or renaming leaves the old file
  intact and no temporary file behind.
* Process level: ``codesign train`` and ``codesign optimize`` are started in a subprocess, SIGKILLed mid-run
  (once their first checkpoint exists), resumed with ``--resume``; the resumed run completes, continues from
  the checkpoint rather than from scratch, every JSON/TOML file parses, every checkpoint loads with
  ``torch.load(weights_only=True)`` and no temporary or staging files are left.
"""

from __future__ import annotations

import json
import os
import signal
import time
import tomllib
from pathlib import Path

import pytest
import torch

from codesign import io as cio
from codesign.runfolder import RunFolder
from tests import data_factories as F


def _temp_files(folder: Path) -> list[str]:
    """Leftovers of interrupted atomic writes (``.NAME.*.tmp``) and staging folders."""
    found = [p for p in folder.rglob("*") if p.name.endswith(".tmp") or p.name.endswith(".partial")]
    found += [p for p in folder.parent.glob(folder.name + ".*") if p.name.endswith((".partial", ".replaced"))]
    return sorted(str(p) for p in found)


# ------------------------------------------------------------------------------------------ unit level


@pytest.fixture
def old_checkpoint(tmp_path) -> Path:
    p = cio.save_checkpoint(tmp_path / "ckpt.pt", {"step": 1, "w": torch.ones(4)})
    assert cio.load_checkpoint(p)["step"] == 1
    return p


@pytest.mark.parametrize("failing", ["os.replace", "os.fsync", "write"])
def test_save_checkpoint_failure_keeps_the_old_file(old_checkpoint, monkeypatch, failing):
    before = old_checkpoint.read_bytes()

    def boom(*a, **k):
        raise OSError(28, "No space left on device (simulated)")

    if failing == "write":
        real_fdopen = os.fdopen

        class _Torn:
            """A file object that writes half of the bytes, then fails (a torn write)."""

            def __init__(self, f):
                self.f = f

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                self.f.close()

            def write(self, data):
                self.f.write(data[: len(data) // 2])
                self.f.flush()
                boom()

            def __getattr__(self, name):
                return getattr(self.f, name)

        monkeypatch.setattr(cio.os, "fdopen", lambda fd, mode: _Torn(real_fdopen(fd, mode)))
    else:
        monkeypatch.setattr(cio.os, failing.split(".")[1], boom)
    with pytest.raises(OSError, match="simulated"):
        cio.save_checkpoint(old_checkpoint, {"step": 2, "w": torch.zeros(4)})
    monkeypatch.undo()
    assert old_checkpoint.read_bytes() == before
    assert cio.load_checkpoint(old_checkpoint)["step"] == 1
    assert sorted(p.name for p in old_checkpoint.parent.iterdir()) == ["ckpt.pt"], "a temporary file was left"


def test_save_checkpoint_serialisation_failure_writes_nothing(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("cannot serialise (simulated)")

    monkeypatch.setattr(cio.torch, "save", boom)
    with pytest.raises(RuntimeError, match="simulated"):
        cio.save_checkpoint(tmp_path / "new.pt", {"step": 1})
    assert list(tmp_path.iterdir()) == []


def test_atomic_json_refuses_nan_and_keeps_the_old_file(tmp_path):
    p = cio.atomic_write_json(tmp_path / "m.json", {"a": 1.0})
    with pytest.raises(ValueError):
        cio.atomic_write_json(p, {"a": float("nan")})
    assert json.loads(p.read_text()) == {"a": 1.0}
    assert sorted(x.name for x in tmp_path.iterdir()) == ["m.json"]


def test_failed_forced_run_loses_nothing(tmp_path):
    """--force builds the new run in a staging folder; until it completes, the old run is untouched."""
    old = F.earlier_run(tmp_path / "run")
    digest = F.tree_digest(old)
    new = RunFolder.open(old, force=True)
    assert new.path != old.resolve() and F.tree_digest(old) == digest
    new.update_metrics({"heldout.after.iou": 0.9})
    # The process dies here (no complete()): the old run is still whole. A later forced run replaces the stale
    # staging folder, and completing swaps it in.
    again = RunFolder.open(old, force=True)
    assert F.tree_digest(old) == digest and again.metrics() == {}
    again.update_metrics({"heldout.after.iou": 0.7})
    assert again.complete() == old.resolve()
    assert json.loads((old / "metrics.json").read_text())["heldout"]["after"]["iou"] == 0.7
    assert not (old / "checkpoints" / "sentinel.bin").exists()
    assert _temp_files(old) == []


# ----------------------------------------------------------------------------------------- process level


def _wait_for(proc, path: Path, timeout: float) -> None:
    t0 = time.monotonic()
    while not path.exists():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the run ended (rc {proc.returncode}) before {path.name} appeared:\n{err.decode()[-3000:]}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            proc.communicate()
            pytest.fail(f"{path} did not appear within {timeout:.0f} s")
        time.sleep(0.05)


def _kill(proc) -> None:
    assert proc.poll() is None, "the run finished before it could be killed; the test needs a longer run"
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL


def _check_files_whole(run: Path) -> None:
    """Every JSON/TOML parses, every checkpoint loads weights-only, no temporary or staging files."""
    for p in run.rglob("*.json"):
        json.loads(p.read_text())
    for p in run.rglob("*.toml"):
        tomllib.loads(p.read_text())
    ckpts = list(run.rglob("*.pt"))
    assert ckpts
    for p in ckpts:
        assert isinstance(torch.load(p, map_location="cpu", weights_only=True), dict), p
    assert _temp_files(run) == []


@pytest.mark.slow
def test_train_killed_mid_run_resumes_to_completion(tmp_path):
    scene = F.write_scene(tmp_path / "scene")
    out = tmp_path / "run"
    args = ["train", str(scene), "--out", str(out), "--max-seconds", "6", "--quiet"]
    proc = F.codesign_subprocess(args, cwd=tmp_path, background=True)
    ckpt = out / "checkpoints" / "base_train.pt"
    # train_field checkpoints every 1000 steps and at the end of training: the first checkpoint is the last.
    _wait_for(proc, ckpt, timeout=240)
    _kill(proc)
    assert json.loads((out / "run.json").read_text())["status"] == "running"
    step_at_kill = int(torch.load(ckpt, map_location="cpu", weights_only=True)["step"])
    assert step_at_kill >= 1

    res = F.codesign_subprocess([*args, "--resume"], cwd=tmp_path, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads((out / "run.json").read_text())["status"] == "complete"
    m = json.loads((out / "metrics.json").read_text())
    assert m["train"]["steps"] >= step_at_kill  # continued from the checkpoint, not from step 0
    assert m["heldout"]["psnr"] is not None
    _check_files_whole(out)


# Enough steps that the kill lands mid-run even when a step takes a few milliseconds.
STEPS = 300


@pytest.mark.slow
def test_optimize_killed_during_codesign_resumes_to_completion(tmp_path, tmp_path_factory):
    base = F.cached_base_checkpoint(tmp_path_factory)
    scene = F.write_scene(tmp_path / "scene", optimize={"steps": STEPS})
    out = tmp_path / "run"
    args = ["optimize", str(scene), "--out", str(out), "--base", str(base), "--no-crosscheck"]
    proc = F.codesign_subprocess([*args, "--quiet"], cwd=tmp_path, background=True)
    ckpt = out / "checkpoints" / "perturbation.pt"  # written every 10 co-design steps (or 20 s)
    _wait_for(proc, ckpt, timeout=240)
    _kill(proc)
    assert json.loads((out / "run.json").read_text())["status"] == "running"
    step_at_kill = int(torch.load(ckpt, map_location="cpu", weights_only=True)["step"])
    assert 1 <= step_at_kill < STEPS

    res = F.codesign_subprocess([*args, "--resume"], cwd=tmp_path, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"resuming co-design at step {step_at_kill}/{STEPS}" in res.stderr
    assert json.loads((out / "run.json").read_text())["status"] == "complete"
    m = json.loads((out / "metrics.json").read_text())
    assert m["optimize"]["steps"] == STEPS
    assert m["heldout"]["after"]["iou"] is not None and (out / "report.html").is_file()
    assert int(torch.load(ckpt, map_location="cpu", weights_only=True)["step"]) == STEPS
    _check_files_whole(out)
