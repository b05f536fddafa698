"""``codesign sweep``: many co-design problems as Ray tasks, on one machine or a cluster.

A sweep file names a scene and what to vary::

    [sweep]
    scene = "default.toml"      # relative to the sweep file (or shared:REL), like paths in scene files
    seeds = [0, 1]              # every trial runs once per seed (default: the scene's own seed)
    cpus_per_trial = 1          # the Ray resources of a trial; its torch/OpenMP threads follow
    gpus_per_trial = "auto"     # "auto": 1 when the cluster has a GPU, else 0 (the pipeline computes on the CPU)
    max_retries = 2             # retries of a trial whose worker process died (Ray's max_retries)

    [grid]                      # every combination of these (TABLE.KEY as with --set, values as in a scene)
    "optimize.lam" = [0.01, 0.1]
    "estimator.card" = ["zoo:tinyseg_miss"]

    [[trial]]                   # extra single trials, once per seed unless the table says seed = N
    "optimize.steps" = 300

Every trial is checked (its scene loaded with its overrides) before Ray starts or anything is written. Paths
in overrides (``estimator.card``, ``object.mesh``) are relative to the scene file, as they would be in it.

What lands in ``DIR`` (``--out``)::

    DIR/sweep.json          the sweep: scene, trials (id, overrides, seed, base), Ray's resources
    DIR/bases/<hash>/       one base field per distinct base configuration (a codesign train-like run folder)
    DIR/trials/<id>/        one ordinary ``codesign optimize`` run folder per trial (metrics.json, report.html)
    DIR/logs/<id>.log       what each task printed, and the traceback of a failure
    DIR/summary.json        [{id, overrides, seed, status, error, metrics, ...}], rewritten as trials finish
    DIR/summary.csv         the same, one row per trial, scalar metrics as columns
    DIR/report.html         the table, and per estimator and object the front of success against ΔE2000

A trial's ``<id>`` is a readable prefix and a hash of the canonical JSON of its overrides and seed, so the same
trial has the same folder in every run of the sweep (``--resume`` finds it). The base field depends only on
the object, the views, the training settings and the seed (and the frames' geometry when ``views.match_frames``
may enlarge the views); trials that agree on those share one base, trained once by a Ray task of its own
that their tasks depend on (an ObjectRef), under ``bases/<hash of that configuration>/``; each trial then runs
``codesign optimize --base`` on it and takes the base's metrics (``base.*``) into its own metrics.json, so a
trial's folder reads like that of a plain ``codesign optimize`` run.

A trial is finished when its run.json says ``complete`` and carries the sweep's mark (metrics.json is written
stage by stage, so its presence alone does not mean that): ``--resume`` skips those and runs the rest,
continuing a half-done trial from its checkpoints. A trial that raises is recorded with its one-line error and
the others go on; one whose worker process dies is retried by Ray (``max_retries``); Ctrl-C cancels the tasks,
shuts Ray down and leaves the unfinished trials unfinished (run folders are written atomically and marked
complete last).
"""

from __future__ import annotations

import csv
import hashlib
import html
import io
import itertools
import json
import logging
import math
import os
import re
import shutil
import socket
import sys
import time
import tomllib
import traceback
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from codesign.errors import InputError
from codesign.io import atomic_write_json, atomic_write_text

__all__ = [
    "RAY_PIN",
    "Trial",
    "SweepPlan",
    "load_sweep",
    "trial_id",
    "base_key",
    "trial_finished",
    "train_shared_base",
    "run_trial",
    "run_sweep",
    "write_summary",
]

RAY_PIN = "ray==2.60.0"
"""The Ray release the ``ray`` extra pins (pyproject.toml)."""

NO_RAY = (f"codesign sweep needs Ray, which is not installed: pip install \"{RAY_PIN}\" "
          "(or pip install -e \".[ray]\" in the checkout)")

SWEEP_KEYS = {"scene", "seeds", "cpus_per_trial", "gpus_per_trial", "max_retries"}
HEADLINE = ("heldout.before.success_rate", "heldout.after.success_rate", "heldout.before.iou", "heldout.after.iou",
            "change.delta_e2000.mean", "change.delta_e2000.p95", "base.heldout.psnr", "timing.total_s")
"""Metrics the CSV and the report put first."""

SUCCESS, IOU, DELTA_E = "heldout.after.success_rate", "heldout.after.iou", "change.delta_e2000.mean"


def _say(quiet: bool, msg: str) -> None:
    if not quiet:
        print(f"[codesign] {msg}", file=sys.stderr, flush=True)


def _one_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__


def _canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, default=str)


def _hash(obj: Any) -> str:
    return hashlib.sha256(_canonical_json(obj).encode("ascii")).hexdigest()


# --------------------------------------------------------------------------------------------- the plan


@dataclass(frozen=True)
class Trial:
    """One co-design run of the sweep: the scene with ``overrides`` (dotted keys) at ``seed``."""

    id: str
    overrides: dict[str, Any]
    seed: int
    base: str
    """The id (hash) of its base field's configuration: ``DIR/bases/<base>/``."""

    def nested(self) -> dict[str, dict[str, Any]]:
        """The overrides as ``{table: {key: value}}`` for :func:`codesign.pipeline.load_scene`, seed included."""
        out = _nest(self.overrides)
        out.setdefault("scene", {})["seed"] = self.seed
        return out


@dataclass
class SweepPlan:
    sweep_path: Path
    scene_path: Path
    trials: list[Trial]
    bases: dict[str, dict]
    """Base id → the configuration it was hashed from."""
    cpus_per_trial: float = 1.0
    gpus_per_trial: float | str = "auto"
    max_retries: int = 2
    duplicates: int = 0
    """Trials named more than once (the grid and a [[trial]] table alike); each runs once."""


def _flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    """Quoted dotted keys (``"optimize.lam" = 1``) and TOML's own dotted keys (``optimize.lam = 1``, which TOML
    makes a nested table) alike → ``{"optimize.lam": 1}``. No config value is a table, so nesting is a key."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def _split_key(dotted: str, where: str) -> tuple[str, str]:
    from codesign import config

    helper = getattr(config, "dotted_overrides", None)
    if helper is not None:  # names checked against the config's tables (one line naming the known keys)
        try:
            ((table, kv),) = helper({dotted: None}).items()
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        return table, next(iter(kv))
    table, sep, key = dotted.partition(".")
    if not sep or not table or not key or "." in key:
        raise InputError(f"{where}: {dotted!r} is not a TABLE.KEY config key (e.g. optimize.lam)")
    return table, key


def _nest(dotted: dict[str, Any]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for k, v in dotted.items():
        table, _, key = k.partition(".")
        out.setdefault(table, {})[key] = v
    return out


def _plain(v: Any) -> Any:
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    return v


def _short(v: Any) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "x".join(_short(x) for x in v)
    if isinstance(v, str):  # a card or a mesh: its name (zoo:NAME, NAME/card.toml, path/mesh.obj)
        return _card_name(v.rsplit(":", 1)[-1]) or v
    return str(v)


def trial_id(overrides: dict[str, Any], seed: int) -> str:
    """A trial's folder name: a readable prefix (what it overrides, its seed) and a hash of the canonical JSON
    of its overrides and seed. The same overrides and seed always give the same id."""
    digest = _hash({"overrides": {k: _plain(v) for k, v in overrides.items()}, "seed": int(seed)})[:10]
    parts = [_short(v) if isinstance(v, str) else f"{k.rsplit('.', 1)[-1]}{_short(v)}"
             for k, v in sorted(overrides.items())] or ["scene"]
    prefix = re.sub(r"[^A-Za-z0-9._-]+", "_", "-".join(parts))[:40].strip("._-") or "trial"
    return f"{prefix}-s{int(seed)}-{digest}"


_MESH_DIGESTS: dict[str, str] = {}


def base_key(scene) -> dict:
    """What a base field depends on (:func:`codesign.pipeline.train_base` with the views ``codesign optimize``
    would train it on): the object (and the mesh file's content), the views, the training settings and the
    seed; and, where ``views.match_frames`` may enlarge the views to the frames' sharpness, the frames'
    settings (all but ``target_mask``, which changes what is scored, not where the object sits)."""
    from codesign.pipeline import resolved_tables

    tables = resolved_tables(scene)
    key: dict[str, Any] = {"object": tables["object"], "views": tables["views"], "train": tables["train"],
                           "seed": tables["scene"]["seed"]}
    mesh = str(scene.mesh_path)
    if not mesh.startswith("procedural:") and Path(mesh).is_file():
        if mesh not in _MESH_DIGESTS:
            _MESH_DIGESTS[mesh] = hashlib.sha256(Path(mesh).read_bytes()).hexdigest()
        key["mesh_sha256"] = _MESH_DIGESTS[mesh]
    if tables["views"].get("match_frames", True):
        key["frames"] = {k: v for k, v in tables["frames"].items() if k != "target_mask"}
        key["scene_dir"] = str(scene.cfg.base_dir)  # relative frame paths are relative to it
    return key


def _read_toml(path: Path, what: str) -> dict:
    if not path.is_file():
        raise InputError(f"{what} not found: {path}")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: invalid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a UTF-8 text file") from None


def _number(v: Any, where: str, *, integer: bool = False, low: float = 0.0) -> float | int:
    ok = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok or not math.isfinite(float(v)) or v < low:
        kind = "an integer" if integer else "a number"
        raise InputError(f"{where}: expected {kind} >= {low:g}, got {v!r}")
    return v


def load_sweep(path: str | Path) -> SweepPlan:
    """Read a sweep file and check every trial by loading the scene with its overrides (no Ray, no output).

    Raises :class:`InputError` (one line) for an unknown table or key, a grid without values, nothing to run,
    an override of the wrong type or out of range, or a scene the sweep file cannot find.
    """
    from codesign.config import resolve_path
    from codesign.pipeline import load_scene

    path = Path(path).expanduser().resolve()
    raw = _read_toml(path, "sweep file")
    name = path.name
    unknown = sorted(set(raw) - {"sweep", "grid", "trial"})
    if unknown:
        raise InputError(f"{name}: unknown table [{unknown[0]}] (known: [sweep], [grid], [[trial]])")
    head = raw.get("sweep")
    if not isinstance(head, dict):
        raise InputError(f"{name}: needs a [sweep] table with scene = \"SCENE.toml\"")
    bad = sorted(set(head) - SWEEP_KEYS)
    if bad:
        raise InputError(f"{name} [sweep]: unknown key {bad[0]!r} (known: {', '.join(sorted(SWEEP_KEYS))})")
    spec = head.get("scene")
    if not isinstance(spec, str) or not spec.strip():
        raise InputError(f"{name} [sweep]: scene must name a scene file (relative to {path.parent})")
    scene_path = resolve_path(spec.strip(), path.parent, what="[sweep] scene")
    if not scene_path.is_file():
        raise InputError(f"{name} [sweep]: scene {spec!r} is not a file ({scene_path})")

    cpus = float(_number(head.get("cpus_per_trial", 1), f"{name} [sweep] cpus_per_trial", low=0.0))
    if cpus <= 0:
        raise InputError(f"{name} [sweep] cpus_per_trial: expected a number > 0, got {cpus:g}")
    gpus = head.get("gpus_per_trial", "auto")
    if gpus != "auto":
        gpus = float(_number(gpus, f"{name} [sweep] gpus_per_trial (or \"auto\")"))
    retries = int(_number(head.get("max_retries", 2), f"{name} [sweep] max_retries", integer=True))

    grid_raw = raw.get("grid", {})
    if not isinstance(grid_raw, dict):
        raise InputError(f"{name}: [grid] must be a table of TABLE.KEY = [values]")
    grid = _flatten(grid_raw)
    for key, values in grid.items():
        if not isinstance(values, list):
            raise InputError(f"{name} [grid] {key}: expected a list of values (a list-valued key takes a list "
                             f"of lists), got {values!r}")
        if not values:
            raise InputError(f"{name} [grid] {key}: the list of values is empty")
    trials_raw = raw.get("trial", [])
    if not isinstance(trials_raw, list) or not all(isinstance(t, dict) for t in trials_raw):
        raise InputError(f"{name}: trials are [[trial]] tables")
    if not grid and not trials_raw:
        raise InputError(f"{name}: nothing to run: give [grid] keys with values or [[trial]] tables")

    seeds = head.get("seeds")
    if seeds is None:
        from codesign.config import load_config

        seeds = [load_config(scene_path).scene.seed]
    if not isinstance(seeds, list) or not seeds:
        raise InputError(f"{name} [sweep] seeds: expected a non-empty list of integers, got {seeds!r}")
    seeds = [int(_number(s, f"{name} [sweep] seeds", integer=True)) for s in seeds]

    # (dotted overrides, seeds) of every trial, grid first, in the file's order.
    wanted: list[tuple[dict[str, Any], list[int], str]] = []
    keys = list(grid)
    for combo in itertools.product(*(grid[k] for k in keys)) if keys else ():
        wanted.append((dict(zip(keys, combo)), seeds, f"{name} [grid]"))
    for i, t in enumerate(trials_raw):
        where = f"{name} [[trial]] #{i + 1}"
        t = dict(t)
        seed = t.pop("seed", None)
        flat = _flatten(t)
        own = seeds if seed is None else [int(_number(seed, f"{where} seed", integer=True))]
        wanted.append((flat, own, where))

    trials: list[Trial] = []
    bases: dict[str, dict] = {}
    seen: set[str] = set()
    duplicates = 0
    for flat, own_seeds, where in wanted:
        for key in flat:
            table, k = _split_key(key, where)
            if (table, k) == ("scene", "seed"):
                raise InputError(f"{where}: scene.seed is set by [sweep] seeds (or seed = N in a [[trial]])")
        for seed in own_seeds:
            nested = _nest(flat)
            nested.setdefault("scene", {})["seed"] = seed
            label = ", ".join(f"{k}={_canonical_json(_plain(v))}" for k, v in flat.items()) or "the scene as it is"
            try:
                scene = load_scene(scene_path, nested)
            except InputError as exc:
                raise InputError(f"{where} ({label}; seed {seed}): {exc}") from None
            # The id hashes the values as the config holds them (1 and 1.0 are one trial).
            canon = {k: _plain(getattr(getattr(scene.cfg, k.partition('.')[0]), k.partition('.')[2])) for k in flat}
            tid = trial_id(canon, seed)
            if tid in seen:
                duplicates += 1
                continue
            seen.add(tid)
            bkey = base_key(scene)
            bid = _hash(bkey)[:16]
            bases.setdefault(bid, bkey)
            trials.append(Trial(id=tid, overrides=canon, seed=seed, base=bid))
    return SweepPlan(sweep_path=path, scene_path=scene_path, trials=trials, bases=bases, cpus_per_trial=cpus,
                     gpus_per_trial=gpus, max_retries=retries, duplicates=duplicates)


# ------------------------------------------------------------------------------------- run folders


def _run_state(folder: Path) -> dict:
    p = folder / "run.json"
    try:
        return json.loads(p.read_text()) if p.is_file() else {}
    except (OSError, ValueError):
        return {}


def trial_finished(folder: str | Path) -> bool:
    """A trial folder the sweep finished: ``run.json`` complete (RunFolder marks that last) with the sweep's
    mark (its base's metrics taken in). metrics.json alone is no sign: it is written stage by stage."""
    st = _run_state(Path(folder))
    return st.get("status") == "complete" and bool(st.get("stages", {}).get("sweep"))


def _base_done(folder: Path) -> bool:
    return _run_state(folder).get("status") == "complete" and (folder / "checkpoints" / "base.pt").is_file()


def _fresh_or_resume(folder: Path) -> bool:
    """Resume a folder with a run.json; clear one without (a task killed before its first write)."""
    if (folder / "run.json").is_file():
        return True
    if folder.exists():
        shutil.rmtree(folder)
    return False


def train_shared_base(scene_path: str | Path, overrides: dict, folder: str | Path, *, quiet: bool = True) -> Path:
    """Train the base field a trial with ``overrides`` needs into ``folder`` (a run folder: config.toml,
    metrics.json with ``base.*``, ``checkpoints/base.pt``), on the views ``codesign optimize`` would train it
    on (``views.match_frames`` included); continue it when ``folder`` holds an unfinished one. Returns the
    checkpoint."""
    from codesign import pipeline
    from codesign.runfolder import RunFolder, write_json

    folder = Path(folder)
    ckpt = folder / "checkpoints" / "base.pt"
    if _base_done(folder):
        return ckpt
    scene = pipeline.load_scene(scene_path, overrides)
    frames = pipeline.build_frames(scene)
    scene, _ = pipeline.views_matching_frames(scene, frames.train + frames.heldout, quiet=quiet)
    run = RunFolder.open(folder, resume=_fresh_or_resume(folder),
                         command=f"codesign sweep: the base field of {scene_path} with {_canonical_json(overrides)}")
    run.write_config(pipeline.resolved_tables(scene))
    write_json(run.file("key.json"), base_key(scene))
    if not (run.stage_done("base") and ckpt.is_file()):
        _, metrics = pipeline.train_base(scene, run, quiet=quiet)
        run.update_metrics(metrics)
        run.mark_stage("base")
    run.complete()
    return ckpt


def _flat_metrics(node: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(node, dict):
        out: dict[str, Any] = {}
        for k, v in node.items():
            out.update(_flat_metrics(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: node}


def _adopt_base(folder: Path, base_ckpt: Path) -> dict:
    """Take the base run's metrics (``base.*``, its ``timing.*``) and training curve into a finished trial,
    rewrite its report and mark it finished for the sweep."""
    from codesign.report import write_report
    from codesign.runfolder import RunFolder

    base_dir = base_ckpt.parent.parent
    base_metrics = _flat_metrics(json.loads((base_dir / "metrics.json").read_text()))
    run = RunFolder(folder, folder, resumed=True)
    run.update_metrics(base_metrics)
    hist = base_dir / "train_history.json"
    if hist.is_file() and not (folder / "train_history.json").is_file():
        atomic_write_text(folder / "train_history.json", hist.read_text())
    write_report(folder)
    run.mark_stage("sweep", {"base": base_dir.name})
    return run.metrics()


def run_trial(scene_path: str | Path, overrides: dict, folder: str | Path, base_ckpt: str | Path) -> dict:
    """One trial: ``codesign optimize`` with ``overrides`` on the shared base into ``folder`` (continued when it
    holds an unfinished run), then the base's metrics taken in. Returns the trial's metrics."""
    from codesign import pipeline

    folder, base_ckpt = Path(folder), Path(base_ckpt)
    if trial_finished(folder):
        return json.loads((folder / "metrics.json").read_text())
    if _run_state(folder).get("status") != "complete":
        resume = _fresh_or_resume(folder)
        with _argv(optimize_command(scene_path, overrides, folder, base_ckpt)):  # what run.json records
            pipeline.run_optimize(scene_path, out=folder, base_checkpoint=base_ckpt, resume=resume, quiet=True,
                                  overrides=overrides)
    return _adopt_base(folder, base_ckpt)


def optimize_command(scene_path: str | Path, overrides: dict, folder: str | Path, base_ckpt: str | Path) -> list[str]:
    """The ``codesign optimize`` command line a trial amounts to (its run.json records it)."""
    nested = {t: dict(kv) for t, kv in overrides.items()}
    seed = nested.get("scene", {}).pop("seed", None)
    cmd = ["codesign", "optimize", str(scene_path), "--out", str(folder), "--base", str(base_ckpt)]
    if seed is not None:
        cmd += ["--seed", str(seed)]
    for table, kv in nested.items():
        for key, value in kv.items():
            cmd += ["--set", f"{table}.{key}={json.dumps(_plain(value))}"]  # JSON scalars and arrays are TOML
    return cmd


@contextmanager
def _argv(cmd: list[str]) -> Iterator[None]:
    import shlex

    old = sys.argv
    sys.argv = [shlex.quote(c) for c in cmd]
    try:
        yield
    finally:
        sys.argv = old


# ------------------------------------------------------------------------------------------- Ray tasks


def _assigned_cpus(default: float) -> float:
    try:
        import ray

        return float(ray.get_runtime_context().get_assigned_resources().get("CPU", default))
    except Exception:  # noqa: BLE001 - outside a Ray task
        return default


def _follow_cpus(cpus: float) -> int:
    """The task's torch and OpenMP threads follow the CPUs Ray gave it."""
    import torch

    n = max(1, int(round(_assigned_cpus(cpus))))
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)
    torch.set_num_threads(n)
    return torch.get_num_threads()


@contextmanager
def _log_to(path: Path) -> Iterator[io.TextIOBase]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8", buffering=1) as f, redirect_stdout(f), redirect_stderr(f):
        yield f


def _task(kind: str, name: str, log: str, cpus: float, fn, *args) -> dict:
    t0 = time.time()
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    with _log_to(Path(log)) as f:
        print(f"--- {kind} {name}: host {socket.gethostname()}, pid {os.getpid()}, "
              f"{time.strftime('%Y-%m-%d %H:%M:%S')}", flush=True)
        try:
            threads = _follow_cpus(cpus)
            value = fn(*args)
            out = {"status": "ok", "value": value, "threads": threads}
        except Exception as exc:  # noqa: BLE001 - a failing trial is recorded; the sweep goes on
            traceback.print_exc(file=f)
            out = {"status": "failed", "error": _one_line(exc)}
        t1 = time.time()
        print(f"--- {kind} {name}: {out['status']} in {t1 - t0:.1f} s", flush=True)
    return out | {"started": t0, "ended": t1, "wall_s": t1 - t0, "host": socket.gethostname(), "pid": os.getpid()}


def base_task(scene_path: str, overrides: dict, folder: str, log: str, cpus: float) -> dict:
    """Ray task: :func:`train_shared_base`; ``value`` is the checkpoint's path."""
    return _task("base", Path(folder).name, log, cpus,
                 lambda: str(train_shared_base(scene_path, overrides, folder)))


def trial_task(scene_path: str, overrides: dict, folder: str, log: str, cpus: float, base: Any) -> dict:
    """Ray task: :func:`run_trial` on ``base`` (a checkpoint path, or the result of the base's task, which Ray
    hands over once that task is done); ``value`` is the trial's metrics."""
    if isinstance(base, dict) and base.get("status") != "ok":
        now = time.time()
        return {"status": "failed", "error": f"base field: {base.get('error')}", "started": now, "ended": now,
                "wall_s": 0.0}
    ckpt = base["value"] if isinstance(base, dict) else base
    return _task("trial", Path(folder).name, log, cpus, lambda: run_trial(scene_path, overrides, folder, ckpt))


# ------------------------------------------------------------------------------------------- the driver


def _import_ray():
    try:
        import ray
    except ImportError:
        raise InputError(NO_RAY) from None
    return ray


def _check_listening(address: str, timeout: float = 10.0) -> None:
    """Fail fast (one line) when nothing listens at a cluster address (ray.init would wait on it for minutes)."""
    if address == "auto":
        return
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep:
        host, port = hostport, "6379"
    host = host.strip("[]")
    if not host or not port.isdigit():
        raise InputError(f"--address {address!r}: expected HOST:PORT (e.g. 10.0.0.5:6379) or ray://HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise InputError(f"--address {address}: nothing is listening there ({why}); start the cluster's head "
                         f"with `ray start --head` and pass the address it prints") from None


def _connect(ray, address: str | None) -> tuple[bool, float]:
    """Start Ray in this process (no address) or join a cluster; returns (whether we must shut it down, seconds)."""
    t0 = time.perf_counter()
    if address is None:
        if ray.is_initialized():  # a caller's Ray (tests, notebooks): use it, leave it running
            return False, 0.0
        ray.init(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
        return True, time.perf_counter() - t0
    _check_listening(address)
    if ray.is_initialized():
        raise InputError("Ray is already running in this process; --address cannot join another cluster")
    try:
        ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    except (ConnectionError, RuntimeError, ValueError, TimeoutError) as exc:
        raise InputError(f"--address {address}: cannot join the Ray cluster ({_one_line(exc)})") from None
    return True, time.perf_counter() - t0


def _ray_error(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException) and cause is not exc:
        return _one_line(cause)
    return _one_line(exc)


def _check_out(out: Path, plan: SweepPlan, resume: bool) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    meta = out / "sweep.json"
    if resume:
        if not meta.is_file():
            raise InputError(f"nothing to resume at {out} (no sweep.json); start the sweep without --resume")
        try:
            old = json.loads(meta.read_text())
        except ValueError:
            raise InputError(f"{meta} is not a sweep.json written by codesign sweep") from None
        if old.get("scene") != str(plan.scene_path):
            raise InputError(f"{out} holds a sweep of {old.get('scene')}, not of {plan.scene_path}")
    elif out.exists() and any(out.iterdir()):
        raise InputError(f"sweep folder {out} already exists; use --resume to continue it (or another --out)")


def run_sweep(sweep_file: str | Path, *, out: str | Path, address: str | None = None,
              max_concurrent: int | None = None, resume: bool = False, quiet: bool = False) -> Path:
    """``codesign sweep``: every trial of the sweep file as a Ray task (module doc); returns report.html's path.

    Everything is checked before Ray starts and before anything is written under ``out``. Without
    ``address`` Ray starts in this process on this machine (or the caller's running Ray is used); with one,
    the driver joins that cluster (``out`` and the scene must then be at the same path on every node).
    """
    ray = _import_ray()
    plan = load_sweep(sweep_file)
    out = Path(out).expanduser().resolve()
    if max_concurrent is not None and max_concurrent < 1:
        raise InputError(f"--max-concurrent must be at least 1, got {max_concurrent}")
    _check_out(out, plan, resume)
    must_shutdown, init_s = _connect(ray, address)
    try:
        resources = {k: float(v) for k, v in ray.cluster_resources().items() if k in ("CPU", "GPU", "memory")}
        gpus = plan.gpus_per_trial
        if gpus == "auto":
            gpus = 1.0 if resources.get("GPU", 0.0) >= 1.0 else 0.0
        if address is None and plan.cpus_per_trial > resources.get("CPU", 0.0):
            raise InputError(f"[sweep] cpus_per_trial = {plan.cpus_per_trial:g}, but Ray has "
                             f"{resources.get('CPU', 0.0):g} CPUs here")
        return _drive(ray, plan, out, resume=resume, max_concurrent=max_concurrent, quiet=quiet, gpus=gpus,
                      ray_info={"address": address or "local", "init_s": init_s, "resources": resources})
    finally:
        if must_shutdown:
            ray.shutdown()


def _entry(t: Trial) -> dict:
    return {"id": t.id, "overrides": t.overrides, "seed": t.seed, "status": "pending", "error": None,
            "metrics": None, "base": t.base, "folder": f"trials/{t.id}"}


def _drive(ray, plan: SweepPlan, out: Path, *, resume: bool, max_concurrent: int | None, quiet: bool,
           gpus: float, ray_info: dict) -> Path:
    from tqdm.auto import tqdm

    (out / "trials").mkdir(parents=True, exist_ok=True)
    (out / "bases").mkdir(exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    atomic_write_json(out / "sweep.json", {
        "sweep_file": str(plan.sweep_path), "scene": str(plan.scene_path), "command": " ".join(sys.argv),
        "started_at": time.time(), "resumed": resume, "cpus_per_trial": plan.cpus_per_trial, "gpus_per_trial": gpus,
        "max_retries": plan.max_retries, "max_concurrent": max_concurrent, "ray": ray_info,
        "trials": [{"id": t.id, "overrides": t.overrides, "seed": t.seed, "base": t.base} for t in plan.trials],
        "bases": plan.bases,
    })
    entries = {t.id: _entry(t) for t in plan.trials}
    todo: list[Trial] = []
    for t in plan.trials:
        folder = out / "trials" / t.id
        if resume and trial_finished(folder):
            entries[t.id].update(status="ok", metrics=json.loads((folder / "metrics.json").read_text()), skipped=True)
        else:
            todo.append(t)
    base_path: dict[str, str] = {}
    for bid in dict.fromkeys(t.base for t in todo):
        if _base_done(out / "bases" / bid):
            base_path[bid] = str(out / "bases" / bid / "checkpoints" / "base.pt")
    to_train = [bid for bid in dict.fromkeys(t.base for t in todo) if bid not in base_path]
    first_of = {}
    for t in todo:
        first_of.setdefault(t.base, t)
    opts = {"num_cpus": plan.cpus_per_trial, "num_gpus": gpus, "max_retries": plan.max_retries}
    remote_base = ray.remote(base_task).options(**opts)
    remote_trial = ray.remote(trial_task).options(**opts)
    scene = str(plan.scene_path)
    done_before = len(plan.trials) - len(todo)
    _say(quiet, f"sweep: {len(plan.trials)} trials ({done_before} finished before), {len(plan.bases)} base field(s) "
                f"({len(to_train)} to train); Ray {ray_info['address']}: {ray_info['resources'].get('CPU', 0):g} CPUs"
                f"{', %g GPUs' % ray_info['resources']['GPU'] if ray_info['resources'].get('GPU') else ''}; "
                f"{plan.cpus_per_trial:g} CPU(s) per trial" + (f", at most {max_concurrent} at once" if max_concurrent else ""))
    if plan.duplicates:
        _say(quiet, f"sweep: {plan.duplicates} trial(s) named twice run once")
    write_summary(out, list(entries.values()), plan)

    queue: list[tuple[str, Any]] = [("base", bid) for bid in to_train] + [("trial", t) for t in todo]
    inflight: dict[Any, tuple[str, Any, float]] = {}
    base_refs: dict[str, Any] = {}
    base_result: dict[str, dict] = {}
    slots = max(1, int(ray_info["resources"].get("CPU", 1) // plan.cpus_per_trial))
    bar = tqdm(total=len(plan.trials), initial=done_before, desc="sweep", unit="trial", disable=quiet,
               file=sys.stderr, dynamic_ncols=True)

    shown = [""]

    def postfix() -> None:
        trials_in = [o for k, o, _ in inflight.values() if k == "trial"]
        bases_in = sum(1 for k, _, _ in inflight.values() if k == "base")
        ready = sum(1 for o in trials_in if o.base in base_path)
        running = min(ready, max(0, slots - bases_in))
        queued = sum(1 for k, _ in queue if k == "trial") + len(trials_in) - running
        failed = sum(1 for e in entries.values() if e["status"] == "failed")
        trained = sum(1 for b in to_train if b in base_result)
        text = f"running {running}, queued {queued}, failed {failed}, bases trained {trained}/{len(to_train)}"
        if text != shown[0]:  # redraw when it changes (tqdm redraws the rate and ETA on its own)
            shown[0] = text
            bar.set_postfix_str(text)

    def finish_trial(t: Trial, res: dict, t_sub: float) -> None:
        e = entries[t.id]
        e["status"] = res["status"]
        e["error"] = res.get("error")
        if res["status"] == "ok":
            e["metrics"] = res["value"]
        elif (out / "trials" / t.id / "metrics.json").is_file():
            e["metrics"] = json.loads((out / "trials" / t.id / "metrics.json").read_text())
        b = base_result.get(t.base, {})
        ready = max(t_sub, float(b.get("ended", 0.0)))
        seen = time.time()
        e["timing"] = {"submitted": t_sub, "ready": ready, "started": res.get("started"), "ended": res.get("ended"),
                       "seen": seen, "wall_s": res.get("wall_s"), "host": res.get("host"), "threads": res.get("threads")}
        if res.get("started") is not None and res.get("ended") is not None:
            e["timing"]["overhead_s"] = max(0.0, res["started"] - ready) + max(0.0, seen - res["ended"])
        write_summary(out, list(entries.values()), plan)
        bar.update(1)
        if res["status"] != "ok":
            bar.write(f"[codesign] trial {t.id} failed: {e['error']}", file=sys.stderr)

    try:
        while queue or inflight:
            while queue and (max_concurrent is None or len(inflight) < max_concurrent):
                kind, item = queue.pop(0)
                now = time.time()
                if kind == "base":
                    t = first_of[item]
                    ref = remote_base.remote(scene, t.nested(), str(out / "bases" / item),
                                             str(out / "logs" / f"base-{item}.log"), plan.cpus_per_trial)
                    base_refs[item] = ref
                    inflight[ref] = ("base", item, now)
                    continue
                t = item
                if t.base in base_result and base_result[t.base]["status"] != "ok":
                    finish_trial(t, {"status": "failed", "error": f"base field: {base_result[t.base]['error']}"}, now)
                    continue
                dep = base_path.get(t.base) or base_refs[t.base]
                ref = remote_trial.remote(scene, t.nested(), str(out / "trials" / t.id),
                                          str(out / "logs" / f"{t.id}.log"), plan.cpus_per_trial, dep)
                inflight[ref] = ("trial", t, now)
                entries[t.id]["status"] = "running"
            postfix()
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=1.0)
            for ref in ready:
                kind, item, t_sub = inflight.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - the worker died max_retries + 1 times, or a dependency did
                    res = {"status": "failed", "error": _ray_error(exc)}
                    if isinstance(exc, ray.exceptions.WorkerCrashedError):
                        res["error"] += f" ({plan.max_retries + 1} attempts: [sweep] max_retries = {plan.max_retries})"
                if kind == "base":
                    base_result[item] = res
                    if res["status"] == "ok":
                        base_path[item] = res["value"]
                    else:
                        bar.write(f"[codesign] base field {item} failed: {res['error']}", file=sys.stderr)
                else:
                    if res["status"] != "ok" and item.base in base_result and base_result[item.base]["status"] != "ok" \
                            and not str(res.get("error", "")).startswith("base field"):
                        res["error"] = f"base field: {base_result[item.base]['error']}"
                    finish_trial(item, res, t_sub)
            postfix()
    except BaseException:
        for ref in inflight:
            ray.cancel(ref, force=True, recursive=True)
        for e in entries.values():
            if e["status"] == "running":
                e["status"] = "cancelled"
        write_summary(out, list(entries.values()), plan)
        raise
    finally:
        bar.close()
    ok = sum(1 for e in entries.values() if e["status"] == "ok")
    failed = sum(1 for e in entries.values() if e["status"] == "failed")
    _say(quiet, f"sweep: {ok} of {len(entries)} trials finished, {failed} failed; {out / 'summary.json'}")
    return out / "report.html"


# ------------------------------------------------------------------------------------------ the summary


def _scalars(metrics: dict | None) -> dict[str, Any]:
    flat = _flat_metrics(metrics or {})
    return {k: v for k, v in flat.items() if isinstance(v, (int, float, str, bool)) or v is None}


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (list, dict)):
        return _canonical_json(v)
    return str(v)


def write_summary(out: Path, entries: list[dict], plan: SweepPlan | None = None) -> None:
    """``summary.json`` (the entries), ``summary.csv`` and ``report.html`` under ``out``, each atomically."""
    atomic_write_json(out / "summary.json", entries)
    keys = list(dict.fromkeys(k for e in entries for k in e["overrides"]))
    scalars = [_scalars(e.get("metrics")) for e in entries]
    metric_cols = [k for k in HEADLINE if any(k in s for s in scalars)]
    metric_cols += sorted({k for s in scalars for k in s} - set(metric_cols))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["id", "status", "seed", *keys, "error", *metric_cols])
    for e, s in zip(entries, scalars):
        w.writerow([e["id"], e["status"], e["seed"], *(_cell(e["overrides"].get(k)) for k in keys),
                    _cell(e.get("error")), *(_cell(s.get(k)) for k in metric_cols)])
    atomic_write_text(out / "summary.csv", buf.getvalue())
    atomic_write_text(out / "report.html", _report(out, entries, keys, plan))


def _get(m: dict | None, dotted: str) -> Any:
    node: Any = m or {}
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _front(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The points no other point beats on both (smaller ΔE2000, higher score), by ΔE2000."""
    best, front = -math.inf, []
    for x, y in sorted(points, key=lambda p: (p[0], -p[1])):
        if y > best:
            front.append((x, y))
            best = y
    return front


def _card_name(card: Any) -> str:
    p = Path(str(card))
    return p.parent.name if p.name == "card.toml" else p.stem


def _figure(rows: list[tuple[int, dict]], title: str) -> str:
    import base64

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4))
    for ax, key, label in ((axes[0], SUCCESS, "held-out success rate after"), (axes[1], IOU, "held-out IoU after")):
        pts = [(n, float(_get(m, DELTA_E)), float(_get(m, key))) for n, m in rows
               if isinstance(_get(m, DELTA_E), (int, float)) and isinstance(_get(m, key), (int, float))]
        if not pts:
            ax.set_visible(False)
            continue
        ax.scatter([p[1] for p in pts], [p[2] for p in pts], s=18, zorder=3)
        for n, x, y in pts:
            ax.annotate(str(n), (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
        front = _front([(x, y) for _, x, y in pts])
        ax.step([p[0] for p in front], [p[1] for p in front], where="post", color="C1", lw=1.2, marker="o",
                mfc="none", ms=9, label="front")
        ax.set_xlabel("mean ΔE2000 of the change")
        ax.set_ylabel(label)
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return f'<img src="data:image/png;base64,{base64.b64encode(buf.getvalue()).decode("ascii")}">'


_CSS = """body{font-family:system-ui,sans-serif;margin:24px auto;max-width:1200px;color:#222}
table{border-collapse:collapse;font-size:.9em} td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}
th{background:#f3f3f3} td.l{text-align:left} .failed{color:#a00} .ok{color:#070} .note{color:#666}"""


def _report(out: Path, entries: list[dict], keys: list[str], plan: SweepPlan | None) -> str:
    def num(v: Any) -> str:
        return "–" if v is None else (f"{v:.3g}" if isinstance(v, float) else html.escape(str(v)))

    counts = {s: sum(1 for e in entries if e["status"] == s) for s in ("ok", "failed", "running", "pending", "cancelled")}
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>codesign sweep</title><style>{_CSS}</style>"
             "</head><body>", "<h1>codesign sweep</h1>"]
    if plan is not None:
        parts.append(f"<p>scene <code>{html.escape(str(plan.scene_path))}</code>, sweep file "
                     f"<code>{html.escape(str(plan.sweep_path))}</code></p>")
    parts.append("<p>" + ", ".join(f"{n} {s}" for s, n in counts.items() if n) + f" of {len(entries)} trials "
                 f"(updated {time.strftime('%Y-%m-%d %H:%M:%S')})</p>")
    groups: dict[tuple[str, str], list[tuple[int, dict]]] = {}
    for n, e in enumerate(entries, 1):
        m = e.get("metrics")
        if e["status"] == "ok" and m:
            groups.setdefault((_card_name(_get(m, "scene.estimator")), str(_get(m, "scene.mesh"))), []).append((n, m))
    parts.append("<h2>Success against the size of the change</h2>")
    if not groups:
        parts.append('<p class="note">no finished trial yet</p>')
    for (est, obj), rows in groups.items():
        parts.append(f"<h3>estimator {html.escape(est)}, object {html.escape(obj)}</h3>")
        parts.append(_figure(rows, "the front (orange) of task success against mean ΔE2000; numbers are rows of "
                                   "the table"))
    parts.append("<h2>Trials</h2><table><tr><th>#</th><th>id</th><th>status</th><th>seed</th>"
                 + "".join(f"<th>{html.escape(k)}</th>" for k in keys)
                 + "<th>success before → after</th><th>IoU after</th><th>mean ΔE2000</th><th>base PSNR</th>"
                   "<th>s</th><th>error</th></tr>")
    for n, e in enumerate(entries, 1):
        m = e.get("metrics")
        report = out / e["folder"] / "report.html"
        link = (f'<a href="{html.escape(e["folder"])}/report.html">{html.escape(e["id"])}</a>'
                if e["status"] == "ok" and report.is_file() else html.escape(e["id"]))
        wall = (e.get("timing") or {}).get("wall_s")
        parts.append(
            f"<tr><td>{n}</td><td class='l'>{link}</td><td class='{e['status']}'>{e['status']}</td><td>{e['seed']}</td>"
            + "".join(f"<td>{html.escape(_cell(e['overrides'].get(k)))}</td>" for k in keys)
            + f"<td>{num(_get(m, 'heldout.before.success_rate'))} → {num(_get(m, SUCCESS))}</td>"
              f"<td>{num(_get(m, IOU))}</td><td>{num(_get(m, DELTA_E))}</td><td>{num(_get(m, 'base.heldout.psnr'))}</td>"
              f"<td>{num(wall)}</td><td class='l'>{html.escape(e.get('error') or '')}</td></tr>")
    parts.append("</table><p class='note'>summary.json and summary.csv beside this page hold every metric; "
                 "each trial's own report.html is linked from its id.</p></body></html>")
    return "\n".join(parts)
