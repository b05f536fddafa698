"""Crash safety: a run killed at any moment leaves only whole files, and ``--resume`` finishes it.

* Unit level: :mod:`codesign.io` writes are atomic — a failure while writing or renaming leaves the old file
  intact and no temporary file behind.
* Stage level: the stage protocol (:class:`codesign.stages.Stage`) marks a stage done only after its outputs
  and metrics, and loads a done stage instead of computing it.
* Process level: ``codesign train`` and ``codesign optimize`` are started in a subprocess, SIGKILLed mid-run
  (once their first checkpoint exists), resumed with ``--resume``; the resumed run completes, continues from
  the checkpoint rather than from scratch, every JSON/TOML file parses, every checkpoint loads with
  ``torch.load(weights_only=True)`` and no temporary or staging files are left. ``codesign optimize --sweep``
  is killed inside each of its stages in turn: each resume redoes only the stage it was killed in, and the
  run ends with an unbroken run's metrics.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
import tomllib
from pathlib import Path

import pytest
import torch

from codesign import io as cio
from codesign.runfolder import RunFolder
from tests import data_factories as F


def _torch_card(scene_folder: Path) -> str:
    """The zoo's tinyseg in its torch form (``card_torch.toml``: the same weights as the ONNX ``zoo:tinyseg``),
    copied into the scene folder; returns the scene-relative card path. Every process here loads the estimator,
    and the torch card loads in ~0.05 s where the ONNX one imports onnx2torch and converts (~2 s a process)."""
    import shutil

    zoo = F.REPO / "estimators" / "tinyseg"
    d = scene_folder / "tinyseg"
    d.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(zoo / "card_torch.toml", d / "card.toml")
    shutil.copyfile(zoo / "model.pt", d / "model.pt")
    return "tinyseg/card.toml"


def _beside(proc):
    """Lower the single-kill optimize scenario's processes (run beside the kill-inside-each-stage test, waited for
    only by a later test) to nice 10: the chain of kills and resumes and its unbroken reference run, which the
    test in the foreground waits for, keep the cores first (the module is CPU-bound on a two-core machine)."""
    try:
        os.setpriority(os.PRIO_PROCESS, proc.pid, 10)
    except OSError:  # already ended, or not allowed here: it just runs at the normal priority
        pass
    return proc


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


def test_resume_deletes_the_temporary_files_of_writes_a_kill_left_half_done(tmp_path):
    """A run killed inside an atomic write leaves its temporary file (SIGKILL runs no cleanup); resuming the run
    deletes it, and keeps every real file, a user's own ``notes.tmp`` included."""
    run = RunFolder.open(tmp_path / "run")
    cio.save_checkpoint(run.file("checkpoints/base_train.pt"), {"step": 25})
    torn = run.path / "checkpoints" / ".base_train.pt.k3x_9q2a.tmp"
    torn.write_bytes(b"half a checkpoint")
    (run.path / "images" / ".after.png.ab12cd34.tmp").write_bytes(b"half a png")
    mine = run.file("notes.tmp")
    mine.write_text("kept")
    assert len(_temp_files(run.path)) == 3
    again = RunFolder.open(tmp_path / "run", resume=True)
    assert _temp_files(again.path) == [str(mine)]
    assert cio.load_checkpoint(again.path / "checkpoints" / "base_train.pt")["step"] == 25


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


def test_a_stage_loads_its_outputs_once_done_and_computes_otherwise(tmp_path):
    """The stage protocol: run.json names the stage while it runs; its metrics and done mark come after its
    outputs; a done stage with its outputs in place is loaded, not computed; a missing output, or ``redo``,
    computes it again."""
    from dataclasses import dataclass

    from codesign.stages import Stage

    @dataclass
    class Toy(Stage):
        name = "toy"
        outputs = ("toy/out.txt",)
        value: int
        seen: list

        def compute(self, run):
            self.seen.append(("running", json.loads((run.path / "run.json").read_text())["running"]["stage"],
                              run.metrics().get("toy")))
            assert not run.stage_done("toy")  # not even when it was done before and is redone now
            cio.atomic_write_text(run.file(self.outputs[0]), str(self.value))
            return self.value, {"toy.value": self.value}

        def load(self, run):
            self.seen.append("load")
            return int((run.path / self.outputs[0]).read_text())

    seen: list = []
    run = RunFolder.open(tmp_path / "run")
    assert not Toy.done(run)
    assert Toy(1, seen).run(run) == 1 and seen == [("running", "toy", None)]  # the metrics come after
    state = json.loads((run.path / "run.json").read_text())
    assert "running" not in state and state["stages"]["toy"]["finished_at"] > 0 and run.metrics()["toy"] == {"value": 1}
    again = RunFolder.open(tmp_path / "run", resume=True)
    assert Toy.done(again) and Toy(2, seen).run(again) == 1 and seen[-1] == "load"  # the outputs, not the inputs
    assert Toy(3, seen).run(again, redo=True) == 3 and again.metrics()["toy"] == {"value": 3}
    (again.path / "toy" / "out.txt").unlink()
    assert not Toy.done(again) and Toy(4, seen).run(again) == 4
    again.start_stage("toy")  # a run killed inside the stage: complete() does not leave it named as running
    again.complete()
    assert "running" not in json.loads((again.path / "run.json").read_text())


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


def _train_killed_and_resumed(tmp_path: Path) -> None:
    scene = F.write_scene(tmp_path / "scene")
    out = tmp_path / "run"
    args = ["train", str(scene), "--out", str(out), "--max-seconds", "3", "--quiet"]
    proc = F.codesign_subprocess(args, cwd=tmp_path, background=True)
    ckpt = out / "checkpoints" / "base_train.pt"
    # The base stage checkpoints every 25 steps and at the end of training; held-out scoring follows it.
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


# Enough steps that the kill lands mid-run even when a step takes a few milliseconds (it lands within ~0.1 s of
# the first checkpoint, at step 10).
STEPS = 150


def _optimize_killed_and_resumed(tmp_path: Path, base: Path) -> None:
    scene = F.write_scene(tmp_path / "scene", optimize={"steps": STEPS},
                          estimator={"card": _torch_card(tmp_path / "scene")})
    out = tmp_path / "run"
    args = ["optimize", str(scene), "--out", str(out), "--base", str(base), "--no-crosscheck"]
    proc = _beside(F.codesign_subprocess([*args, "--quiet"], cwd=tmp_path, background=True))
    ckpt = out / "checkpoints" / "perturbation.pt"  # written every 10 co-design steps (or 20 s)
    _wait_for(proc, ckpt, timeout=240)
    _kill(proc)
    assert json.loads((out / "run.json").read_text())["status"] == "running"
    step_at_kill = int(torch.load(ckpt, map_location="cpu", weights_only=True)["step"])
    assert 1 <= step_at_kill < STEPS

    res = _beside(F.codesign_subprocess([*args, "--resume"], cwd=tmp_path, background=True, text=True))
    try:
        _, err = res.communicate(timeout=300)
    finally:
        if res.poll() is None:
            res.kill()
            res.communicate()
    assert res.returncode == 0, err[-3000:]
    assert f"resuming co-design at step {step_at_kill}/{STEPS}" in err
    assert json.loads((out / "run.json").read_text())["status"] == "complete"
    m = json.loads((out / "metrics.json").read_text())
    assert m["optimize"]["steps"] == STEPS
    assert m["heldout"]["after"]["iou"] is not None and (out / "report.html").is_file()
    assert int(torch.load(ckpt, map_location="cpu", weights_only=True)["step"]) == STEPS
    _check_files_whole(out)


class _Beside:
    """A scenario run in a thread of its own (its work is in the subprocesses it starts and kills, so a second
    core runs it beside the test in the foreground); :meth:`result` waits for it and raises what it raised."""

    def __init__(self, fn, *args) -> None:
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(fn, *args), daemon=True)
        self.thread.start()

    def _run(self, fn, *args) -> None:
        try:
            fn(*args)
        except BaseException as exc:  # noqa: BLE001 - an assertion or pytest.fail, raised again by result()
            self.error = exc

    def result(self, timeout: float = 900) -> None:
        self.thread.join(timeout)
        assert not self.thread.is_alive(), f"the scenario did not end within {timeout:.0f} s"
        if self.error is not None:
            raise self.error


_SINGLE_KILLS = {"test_train_killed_mid_run_resumes_to_completion": "train",
                 "test_optimize_killed_during_codesign_resumes_to_completion": "optimize"}


@pytest.fixture(scope="module")
def killed_once(request, tmp_path_factory):
    """The single-kill scenarios (``codesign train`` and ``codesign optimize`` killed once, then resumed) of the
    tests at the end of this module, those of them selected, started as soon as the first process-level test
    runs; each test waits for its own."""
    wanted = {_SINGLE_KILLS[item.name] for item in request.session.items
              if item.module is request.module and item.name in _SINGLE_KILLS}
    runs = {}
    if "train" in wanted:
        runs["train"] = _Beside(_train_killed_and_resumed, tmp_path_factory.mktemp("train_killed"))
    if "optimize" in wanted:
        base = F.cached_base_checkpoint(tmp_path_factory)  # here, while the train scenario runs
        runs["optimize"] = _Beside(_optimize_killed_and_resumed, tmp_path_factory.mktemp("optimize_killed"), base)
    yield runs
    for run in runs.values():
        run.thread.join(900)


# ------------------------------------------------------------------------- a kill inside every stage


def _mitsuba_works() -> bool:
    try:
        import drjit
        import mitsuba  # noqa: F401

        return drjit.detail.llvm_version() >= (19,)
    except Exception:  # noqa: BLE001 - no mitsuba extra, no LLVM: the cross-check cannot run here
        return False


def _state(out: Path) -> dict:
    try:
        return json.loads((out / "run.json").read_text())
    except (OSError, ValueError):  # not written yet
        return {}


def _comparable(m: dict) -> dict:
    """metrics.json without what depends on the clock: ``timing.*``, rates (``*_per_s``), a λ's ``optimize_s``."""
    m = {k: v for k, v in m.items() if k != "timing"}
    if "sweep" in m:
        m["sweep"] = [{k: v for k, v in row.items() if k != "optimize_s"} for row in m["sweep"]]
    for table in m.values():
        for sub in table.values() if isinstance(table, dict) else ():
            if isinstance(sub, dict):
                for k in [k for k in sub if k.endswith("_per_s")]:
                    sub.pop(k)
    return m


# (stage, when to kill it): a file the stage writes while it runs, once run.json says it is running.
_KILLS = [
    ("base", "checkpoints/base_train.pt"),  # training checkpoints every 25 steps (of 50)
    ("codesign", "checkpoints/perturbation.pt"),  # every 10 co-design steps (of 60)
    ("bake", None),  # as soon as it starts
    ("crosscheck", None),
    ("lambda_sweep", "checkpoints/lambda_sweep.json"),  # the first λ's row is kept (of 3)
]
_OUTPUTS = {"base": "checkpoints/base.pt", "codesign": "checkpoints/perturbation.pt", "bake": "texture/baked.obj",
            "crosscheck": "images/mitsuba/uniform", "lambda_sweep": "sweep.json"}


def _mtimes(path: Path) -> dict[str, int]:
    """Modification times of a file, or of every file under a folder."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    assert files, f"{path} is missing"
    return {str(p): p.stat().st_mtime_ns for p in files}


@pytest.mark.slow
def test_optimize_killed_inside_each_stage_redoes_only_that_stage(tmp_path, killed_once):
    """``codesign optimize --sweep`` SIGKILLed inside each stage in turn (base training, co-design, bake, the
    Mitsuba cross-check where it runs, the λ sweep) and resumed each time: a resumed process loads the stages
    done before (their done marks and outputs untouched), redoes only the interrupted one, and the run ends
    with the metrics of an unbroken run (but for timings). (``killed_once``: the single-kill scenarios run
    beside this test.)"""
    mitsuba = _mitsuba_works()
    kills = [k for k in _KILLS if mitsuba or k[0] != "crosscheck"]
    scene = F.write_scene(tmp_path / "scene", train={"max_seconds": 0.0, "steps": 50}, frames={"per_background": 3},
                          optimize={"steps": 60, "lambdas": [0.0, 0.1, 0.3]},
                          crosscheck={"enabled": mitsuba, "spp": 16, "max_frames": 2},
                          estimator={"card": _torch_card(tmp_path / "scene")})
    args = ["optimize", str(scene), "--sweep"]
    # The unbroken run, whose metrics the resumed run must end with, runs beside the killed ones (its own folder,
    # its own process; a machine's second core is otherwise idle here).
    with open(tmp_path / "unbroken.txt", "wb") as unbroken_log:
        unbroken = F.codesign_subprocess([*args, "--out", str(tmp_path / "unbroken"), "--quiet"], cwd=tmp_path,
                                         background=True, stdout=unbroken_log, stderr=unbroken_log)
    try:
        _kill_inside_each_stage_and_resume(tmp_path, args, kills)
    except BaseException:
        unbroken.kill()  # the test failed: do not leave the unbroken run behind
        unbroken.wait()
        raise
    unbroken.wait(timeout=300)
    assert unbroken.returncode == 0, (tmp_path / "unbroken.txt").read_text()[-3000:]
    reference = json.loads((tmp_path / "unbroken" / "metrics.json").read_text())
    out = tmp_path / "run"
    m = json.loads((out / "metrics.json").read_text())
    assert _comparable(m) == _comparable(json.loads(json.dumps(reference).replace(str(tmp_path / "unbroken"), str(out))))


def _kill_inside_each_stage_and_resume(tmp_path: Path, args: list[str], kills: list) -> None:
    """The killed and resumed processes of the test above, in ``tmp_path / "run"``, through the final resume."""
    out = tmp_path / "run"
    marks: dict[str, object] = {}  # stage -> its done mark, as first seen
    mtimes: dict[str, dict] = {}  # stage -> mtimes of its main output, as first seen
    for i, (stage, marker) in enumerate(kills):
        with open(tmp_path / f"log{i}.txt", "wb") as log:
            proc = F.codesign_subprocess([*args, "--out", str(out), *(["--resume"] if i else [])], cwd=tmp_path,
                                         background=True, stdout=log, stderr=log)
            t0 = time.monotonic()
            while not ((_state(out).get("running") or {}).get("stage") == stage
                       and (marker is None or (out / marker).exists())):
                if proc.poll() is not None:
                    pytest.fail(f"the run ended (rc {proc.returncode}) before it was inside {stage}:\n"
                                f"{(tmp_path / f'log{i}.txt').read_text()[-3000:]}")
                assert time.monotonic() - t0 < 240, f"{stage} did not start within 240 s"
                time.sleep(0.02)
            _kill(proc)
        state = _state(out)
        assert state["status"] == "running" and stage not in state.get("stages", {}), f"killed after {stage} ended"
        done = [s for s, _ in kills[:i]]
        assert [s for s in state["stages"] if s in _OUTPUTS] == done
        for s in done:  # a stage done before is neither redone nor rewritten by the processes after it
            marks.setdefault(s, state["stages"][s])
            mtimes.setdefault(s, _mtimes(out / _OUTPUTS[s]))
            assert state["stages"][s] == marks[s], f"{s} was redone"
            assert _mtimes(out / _OUTPUTS[s]) == mtimes[s], f"{s}'s outputs were rewritten"
        if i:
            said = (tmp_path / f"log{i}.txt").read_text()
            for s in done[:-1]:
                assert f"{s}: done earlier in this run folder; loading its outputs" in said
    if "codesign" in [s for s, _ in kills]:
        log = (tmp_path / f"log{[s for s, _ in kills].index('codesign') + 1}.txt").read_text()
        assert "resuming co-design at step " in log

    res = F.codesign_subprocess([*args, "--out", str(out), "--resume"], cwd=tmp_path, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    state = _state(out)
    assert state["status"] == "complete" and "running" not in state
    assert "sweep: λ = 0 done earlier" in res.stderr and "sweep: λ = 0.1\n" in res.stderr  # its first row kept
    for s, _ in kills[:-1]:
        assert f"{s}: done earlier in this run folder; loading its outputs" in res.stderr
        assert state["stages"][s] == marks[s] and _mtimes(out / _OUTPUTS[s]) == mtimes[s]
    m = json.loads((out / "metrics.json").read_text())
    assert len(m["sweep"]) == 3 and (out / "report.html").is_file()
    assert not list((out / "checkpoints").glob("lambda_sweep_*.pt"))
    _check_files_whole(out)


# ------------------------------------------------------------------------------------ a single kill


@pytest.mark.slow
def test_train_killed_mid_run_resumes_to_completion(killed_once):
    """``codesign train`` killed once its first checkpoint exists; ``--resume`` continues from it and completes."""
    killed_once["train"].result()


@pytest.mark.slow
def test_optimize_killed_during_codesign_resumes_to_completion(killed_once):
    """``codesign optimize`` killed during co-design; ``--resume`` continues at the step it was killed at."""
    killed_once["optimize"].result()
