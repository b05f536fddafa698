"""Run folders: where a command writes its results, never clobbering an earlier run.

Layout::

    RUN/config.toml      the resolved config (enough to rerun)
    RUN/run.json         status ("running" | "complete"), command, timestamps, stage marks (``stages``: the
                         stages done; ``running``: the stage under way)
    RUN/metrics.json     the figures (schema in README.md)
    RUN/images/          before/after composites, estimator outputs, Mitsuba renders
    RUN/texture/         the baked mesh (OBJ + MTL + PNG)
    RUN/checkpoints/     base field, perturbation, optimiser state
    RUN/report.html      the self-contained report

Rules: a new run refuses an existing folder unless ``resume`` (continue it) or ``force`` (replace it). A forced
run is built in a staging folder beside the old one and swapped in only when it completes, so an interrupted
forced run loses nothing. Every file is written atomically (temporary file + rename); resuming deletes the
temporary files of writes that a killed run left half-done.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import tomli_w

from codesign.errors import InputError
from codesign.io import atomic_write_json, atomic_write_text, remove_torn_writes

__all__ = ["RunFolder", "jsonable", "write_json"]


def jsonable(obj: Any) -> Any:
    """``obj`` as JSON can hold it: dict keys as strings, tuples as lists, 0-d tensors and numpy scalars as numbers,
    NaN and infinities as ``None`` (a missing figure)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item) and getattr(obj, "ndim", 1) == 0:
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):  # NaN/inf are not JSON; a missing figure is null
        return None
    return obj


def write_json(path: str | Path, obj: Any) -> Path:
    """Atomic JSON write; NaN becomes null (a missing figure), tensors and numpy scalars become numbers."""
    return atomic_write_json(path, jsonable(obj))


class RunFolder:
    """A run folder being written. Use :meth:`open`, then :meth:`complete` at the end."""

    def __init__(self, final: Path, work: Path, resumed: bool):
        self.final = final
        self.path = work
        self.resumed = resumed
        for sub in ("images", "texture", "checkpoints"):
            (self.path / sub).mkdir(parents=True, exist_ok=True)

    @classmethod
    def open(cls, out: str | Path, *, force: bool = False, resume: bool = False, command: str = "") -> "RunFolder":
        final = Path(out).expanduser().resolve()
        staging = final.with_name(final.name + ".partial")
        if force and resume:
            raise InputError("--force and --resume exclude each other: resume continues a run, force replaces it")
        if final.exists() and not final.is_dir():
            raise InputError(f"--out {final} exists and is not a folder")
        if resume:
            for cand in (staging, final):
                if (cand / "run.json").exists():
                    remove_torn_writes(cand)  # the temporary files of writes the interrupted run was killed in
                    run = cls(final, cand, resumed=True)
                    run._mark(status="running", resumed_at=time.time())
                    return run
            raise InputError(f"nothing to resume at {final} (no run.json); start a new run without --resume")
        if final.exists() and any(final.iterdir()) and not force:
            raise InputError(f"run folder {final} already exists; use --resume to continue it or --force to replace it")
        work = staging if (force and final.exists()) else final
        if work.exists():
            shutil.rmtree(work)  # a stale staging folder of an earlier forced run that never completed
        work.mkdir(parents=True)
        run = cls(final, work, resumed=False)
        run._mark(status="running", command=command or " ".join(sys.argv), started_at=time.time(), stages={})
        return run

    # -- state ---------------------------------------------------------------------------------------------
    def _read(self) -> dict:
        p = self.path / "run.json"
        return json.loads(p.read_text()) if p.exists() else {}

    def _mark(self, **kv: Any) -> None:
        state = self._read()
        state.update(kv)
        write_json(self.path / "run.json", state)

    def stage_done(self, name: str) -> bool:
        """Whether stage ``name`` marked itself done (:meth:`mark_stage`)."""
        return bool(self._read().get("stages", {}).get(name))

    def start_stage(self, name: str) -> None:
        """Record that stage ``name`` is running (run.json ``running``: what an interrupted run was doing); a
        stage done before and now redone is not done until it marks itself again."""
        state = self._read()
        state.get("stages", {}).pop(name, None)
        write_json(self.path / "run.json", state | {"running": {"stage": name, "since": time.time()}})

    def mark_stage(self, name: str, info: Any = True) -> None:
        """Mark stage ``name`` done (run.json ``stages.NAME = info``), after its outputs are written."""
        state = self._read()
        state.setdefault("stages", {})[name] = info
        if (state.get("running") or {}).get("stage") == name:
            state.pop("running")
        write_json(self.path / "run.json", state)

    # -- files ---------------------------------------------------------------------------------------------
    def file(self, rel: str) -> Path:
        p = self.path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def write_config(self, tables: dict) -> Path:
        return atomic_write_text(self.path / "config.toml", tomli_w.dumps(tables))

    def metrics(self) -> dict:
        p = self.path / "metrics.json"
        return json.loads(p.read_text()) if p.exists() else {}

    def update_metrics(self, flat: dict[str, Any]) -> dict:
        """Merge dotted keys (``heldout.after.iou``) into metrics.json as nested tables."""
        m = self.metrics()
        for key, value in flat.items():
            node = m
            *parents, leaf = key.split(".")
            for part in parents:
                node = node.setdefault(part, {})
            node[leaf] = jsonable(value)
        write_json(self.path / "metrics.json", m)
        return m

    def complete(self) -> Path:
        """Mark the run complete; a forced run's staging folder replaces the old run now."""
        state = self._read()
        state.pop("running", None)
        write_json(self.path / "run.json", state | {"status": "complete", "finished_at": time.time()})
        if self.path != self.final:
            trash = self.final.with_name(self.final.name + ".replaced")
            if trash.exists():
                shutil.rmtree(trash)
            if self.final.exists():
                os.replace(self.final, trash)
            os.replace(self.path, self.final)
            shutil.rmtree(trash, ignore_errors=True)
            self.path = self.final
        return self.final
