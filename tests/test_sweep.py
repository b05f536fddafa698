"""``codesign sweep``: trials as Ray tasks on a local Ray (two CPUs), on the tiny scene of the reliability tests
with a 20-step base field, so a trial takes seconds.

One sweep (module fixture) holds every kind of trial: two that share a base field, one on another seed (its
own base), one that raises inside the run (a loss the estimator's task cannot take), one whose estimator kills
its worker process once (Ray retries it) and one whose estimator always does (recorded after the retries).
The tests read what it left; ``--resume`` runs on a copy of it. Bad input (exit 2, one line, nothing written)
needs ray importable but no Ray running.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import shutil
import signal
import socket
import sys
import time
from pathlib import Path

import pytest

from codesign import cli
from codesign.sweep import NO_RAY, load_sweep, trial_finished, trial_id
from tests import data_factories as F

HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="ray is not installed (pip install -e '.[ray]')")

TRAIN = {"max_seconds": 0.0, "steps": 20}  # a base field in ~1 s, the same every time (a step budget)


def _run(argv, capsys) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _dying_card(folder: Path, name: str, *, always: bool) -> Path:
    """A python estimator card whose factory kills its process (os._exit): once (a marker file remembers), or
    every time; otherwise a small conv net. Stands in for a worker that dies (a segfault, the OOM killer)."""
    d = folder / name
    d.mkdir(parents=True)
    (d / f"{name}.py").write_text(
        "import os\nfrom pathlib import Path\nimport torch\n"
        f"MARK = Path(__file__).with_name('died')\nALWAYS = {always}\n"
        "def make(card):\n"
        "    if ALWAYS or not MARK.exists():\n"
        "        MARK.write_text(str(os.getpid()))\n"
        "        os._exit(3)\n"
        "    torch.manual_seed(0)\n"
        "    return torch.nn.Conv2d(3, 1, 3, padding=1)\n")
    (d / "card.toml").write_text(
        f'[estimator]\nkind = "python"\nentry = "{name}:make"\ntask = "segmentation"\nname = "{name}"\n'
        '[input]\nsize = [48, 48]\n[output]\nactivation = "sigmoid"\nchannel = 0\n')
    return d / "card.toml"


def _sweep_file(folder: Path, text: str, name: str = "sweep.toml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(text)
    return folder / name


SWEEP = """
[sweep]
scene = "scene.toml"
seeds = [0]
max_retries = 1

[grid]
"optimize.lam" = [0.01, 0.1]

[[trial]]                 # raises inside the run
"optimize.loss" = "ce"

[[trial]]                 # its worker dies once, then it runs
"estimator.card" = "dies_once/card.toml"

[[trial]]                 # its worker dies every time
"estimator.card" = "dies_always/card.toml"

[[trial]]                 # another seed: another base field
seed = 1
"optimize.lam" = 0.01
"""


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def swept(ray_local, tmp_path_factory):
    """The sweep above, run once through the CLI: (sweep file, out folder, exit code, stderr, seconds)."""
    root = tmp_path_factory.mktemp("sweep")
    F.write_scene(root, train=TRAIN)
    _dying_card(root, "dies_once", always=False)
    _dying_card(root, "dies_always", always=True)
    sweep = _sweep_file(root, SWEEP)
    out = root / "out"
    t0 = time.perf_counter()
    rc = cli.main(["sweep", str(sweep), "--out", str(out), "--quiet"])
    return {"root": root, "sweep": sweep, "out": out, "rc": rc, "seconds": time.perf_counter() - t0}


def _summary(out: Path) -> dict[str, dict]:
    return {e["id"]: e for e in json.loads((out / "summary.json").read_text())}


def _by(summary: dict[str, dict], **match) -> dict:
    hits = [e for e in summary.values() if all(e["overrides"].get(k) == v for k, v in match.items() if k != "seed")
            and e["seed"] == match.get("seed", 0) and set(e["overrides"]) == set(match) - {"seed"}]
    assert len(hits) == 1, (match, list(summary))
    return hits[0]


def _metric(m: dict, dotted: str):
    for part in dotted.split("."):
        m = m[part]
    return m


# ----------------------------------------------------------------------------------------- the sweep


@needs_ray
def test_a_failing_trial_is_recorded_and_the_others_finish(swept):
    assert swept["rc"] == 0
    s = _summary(swept["out"])
    assert len(s) == 6
    bad = _by(s, **{"optimize.loss": "ce"})
    assert bad["status"] == "failed"
    assert bad["error"].startswith("InputError: optimize.loss = 'ce' does not apply to a segmentation estimator")
    assert "\n" not in bad["error"]
    assert "Traceback" in (swept["out"] / "logs" / f"{bad['id']}.log").read_text()  # the whole story in its log
    for lam in (0.01, 0.1):
        e = _by(s, **{"optimize.lam": lam})
        assert e["status"] == "ok" and e["error"] is None
        folder = swept["out"] / "trials" / e["id"]
        assert trial_finished(folder)
        m = json.loads((folder / "metrics.json").read_text())
        assert m == e["metrics"]
        assert 0.0 <= m["heldout"]["after"]["iou"] <= 1.0 and m["optimize"]["steps"] == 3
        assert (folder / "report.html").is_file() and (folder / "texture" / "texture.png").is_file()
        assert e["timing"]["threads"] == 1  # torch's threads follow the one CPU the task asked for


@needs_ray
def test_a_trial_whose_worker_dies_is_retried_up_to_max_retries(swept):
    s = _summary(swept["out"])
    once = _by(s, **{"estimator.card": "dies_once/card.toml"})
    assert (swept["root"] / "dies_once" / "died").is_file()  # its first worker did die
    assert once["status"] == "ok", once["error"]
    assert trial_finished(swept["out"] / "trials" / once["id"])
    always = _by(s, **{"estimator.card": "dies_always/card.toml"})
    assert always["status"] == "failed"
    assert "WorkerCrashedError" in always["error"] and "2 attempts" in always["error"], always["error"]
    assert not (swept["out"] / "trials" / always["id"]).exists()


@needs_ray
def test_trials_that_share_a_base_configuration_share_one_trained_base(swept):
    out = swept["out"]
    s = _summary(out)
    bases = sorted(p.name for p in (out / "bases").iterdir())
    assert len(bases) == 2  # seed 0 (five trials) and seed 1
    seed0 = [e for e in s.values() if e["seed"] == 0 and e["status"] == "ok"]
    assert len(seed0) == 3 and len({e["base"] for e in seed0}) == 1
    (b0,) = {e["base"] for e in seed0}
    seed1 = _by(s, seed=1, **{"optimize.lam": 0.01})
    assert seed1["status"] == "ok" and seed1["base"] != b0 and {b0, seed1["base"]} == set(bases)
    base_metrics = json.loads((out / "bases" / b0 / "metrics.json").read_text())
    assert json.loads((out / "bases" / b0 / "run.json").read_text())["status"] == "complete"
    for e in seed0:
        m = e["metrics"]
        assert m["base"]["checkpoint"] == str(out / "bases" / b0 / "checkpoints" / "base.pt")
        assert m["base"]["heldout"] == base_metrics["base"]["heldout"]  # the base's figures, taken in
        assert m["base"]["train"]["steps"] == TRAIN["steps"]
        ckpts = {p.name for p in (out / e["folder"] / "checkpoints").iterdir()}
        assert "base.pt" not in ckpts and "base_train.pt" not in ckpts  # no trial trained a base of its own
    # One base task per base: each base log holds one run.
    logs = sorted((out / "logs").glob("base-*.log"))
    assert [p.name for p in logs] == [f"base-{b}.log" for b in bases]
    assert all(p.read_text().count(": ok in ") == 1 for p in logs)


@needs_ray
def test_summary_json_and_csv(swept):
    out = swept["out"]
    entries = json.loads((out / "summary.json").read_text())
    assert [list(e)[:6] for e in entries] == [["id", "overrides", "seed", "status", "error", "metrics"]] * len(entries)
    for e in entries:  # ids are the stable hash of overrides and seed; the folder is named by it
        assert e["id"] == trial_id(e["overrides"], e["seed"])
        assert e["folder"] == f"trials/{e['id']}"
    assert len({e["id"] for e in entries}) == len(entries)
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [r["id"] for r in rows] == [e["id"] for e in entries]
    assert {"optimize.lam", "optimize.loss", "estimator.card", "heldout.after.success_rate",
            "change.delta_e2000.mean"} <= set(rows[0])
    for r, e in zip(rows, entries):
        assert r["status"] == e["status"] and int(r["seed"]) == e["seed"] and r["error"] == (e["error"] or "")
        if e["status"] == "ok":
            assert float(r["heldout.after.iou"]) == e["metrics"]["heldout"]["after"]["iou"]
            assert float(r["change.delta_e2000.mean"]) == e["metrics"]["change"]["delta_e2000"]["mean"]
    page = (out / "report.html").read_text()
    for e in entries:
        link = f'href="trials/{e["id"]}/report.html"'
        assert (link in page) == (e["status"] == "ok"), e["id"]
    # A front per estimator and object: the zoo's tinyseg and the card that died once, on the procedural can.
    assert page.count("data:image/png;base64,") == 2
    assert "<h3>estimator tinyseg, object procedural:can</h3>" in page
    assert "<h3>estimator dies_once, object procedural:can</h3>" in page
    assert "mean ΔE2000" in page
    sweep_meta = json.loads((out / "sweep.json").read_text())
    assert sweep_meta["ray"]["resources"]["CPU"] == 2.0 and len(sweep_meta["trials"]) == len(entries)
    assert swept["seconds"] < 240


@needs_ray
def test_resume_skips_finished_trials_and_finishes_an_interrupted_one(swept, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(swept["out"], out)
    s = _summary(out)
    keep = _by(s, **{"optimize.lam": 0.01})
    cut = _by(s, **{"optimize.lam": 0.1})
    # The state a killed trial leaves: run.json "running", no report, the stages after co-design undone.
    folder = out / cut["folder"]
    state = json.loads((folder / "run.json").read_text())
    state["status"] = "running"
    state["stages"].pop("sweep")
    (folder / "run.json").write_text(json.dumps(state))
    (folder / "report.html").unlink()
    shutil.rmtree(folder / "texture")
    assert not trial_finished(folder)
    kept = out / keep["folder"] / "metrics.json"
    kept_bytes, kept_mtime = kept.read_bytes(), kept.stat().st_mtime_ns
    base_runs = {p.name: (p / "run.json").read_bytes() for p in (out / "bases").iterdir()}
    # The same scene; a sweep file naming the grid only (trial ids are content-addressed, so they are found).
    sweep = _sweep_file(swept["root"], '[sweep]\nscene = "scene.toml"\nseeds = [0]\n[grid]\n"optimize.lam" = [0.01, 0.1]\n',
                        name="grid_only.toml")
    rc, stdout, err = _run(["sweep", str(sweep), "--out", str(out), "--resume", "-q"], capsys)
    assert rc == 0, err
    assert stdout.strip() == f"report: {out / 'report.html'}"
    assert kept.read_bytes() == kept_bytes and kept.stat().st_mtime_ns == kept_mtime  # skipped
    assert trial_finished(folder) and (folder / "report.html").is_file() and (folder / "texture" / "texture.png").is_file()
    again = json.loads((folder / "metrics.json").read_text())
    assert again["heldout"]["after"]["iou"] == cut["metrics"]["heldout"]["after"]["iou"]  # continued, not redone wrong
    assert {p.name: (p / "run.json").read_bytes() for p in (out / "bases").iterdir()} == base_runs  # no base retrained
    assert [e["status"] for e in json.loads((out / "summary.json").read_text())] == ["ok", "ok"]
    # Without --resume the finished folder is refused and left alone.
    digest = F.tree_digest(out)
    rc, _, err = _run(["sweep", str(sweep), "--out", str(out), "-q"], capsys)
    assert rc == 2 and "--resume" in err and F.tree_digest(out) == digest


# ----------------------------------------------------------------------------------------- bad input


def test_trial_ids_are_stable_and_follow_the_values_the_config_holds(tmp_path):
    a = trial_id({"optimize.lam": 0.3, "estimator.card": "zoo:tinyseg_miss"}, 0)
    assert a == trial_id({"estimator.card": "zoo:tinyseg_miss", "optimize.lam": 0.3}, 0)
    assert a.startswith("tinyseg_miss-lam0.3-s0-")
    assert a != trial_id({"optimize.lam": 0.3, "estimator.card": "zoo:tinyseg_miss"}, 1)
    assert a != trial_id({"optimize.lam": 0.31, "estimator.card": "zoo:tinyseg_miss"}, 0)
    F.write_scene(tmp_path, train=TRAIN)
    sweep = _sweep_file(tmp_path, '[sweep]\nscene = "scene.toml"\nseeds = [0, 1]\n'
                                  '[grid]\n"optimize.lam" = [1, 1.0, 0.5]\n[[trial]]\noptimize.lam = 0.5\nseed = 1\n')
    plan = load_sweep(sweep)
    assert [(t.overrides, t.seed) for t in plan.trials] == [
        ({"optimize.lam": 1.0}, 0), ({"optimize.lam": 1.0}, 1), ({"optimize.lam": 0.5}, 0), ({"optimize.lam": 0.5}, 1)]
    assert plan.duplicates == 3  # 1 and 1.0 are one value; the [[trial]] repeats a grid point
    assert len(plan.bases) == 2  # λ does not touch the base field; the seed does


def test_sweep_has_help_and_is_listed(capsys):
    rc, out, err = _run(["sweep", "--help"], capsys)
    assert rc == 0 and "Usage:" in out and "--address" in out and "--max-concurrent" in out and "--resume" in out
    rc, out, _ = _run(["--help"], capsys)
    assert rc == 0 and "sweep" in out


def test_the_example_sweep_file_checks_out():
    plan = load_sweep(F.REPO / "scenes" / "sweep_default.toml")
    assert plan.scene_path == F.REPO / "scenes" / "default.toml"
    assert len(plan.trials) == 8  # 3 λ x 2 seeds, and the detector trial on both seeds
    assert {t.seed for t in plan.trials} == {0, 1} and len(plan.bases) == 2  # one base field per seed
    assert {t.overrides.get("estimator.card") for t in plan.trials} == {"zoo:tinyseg_miss", "zoo:tinydet_miss"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


BAD = {
    "unknown key": ('[sweep]\nscene = "scene.toml"\n[grid]\n"optimize.lamm" = [0.1]\n', "'lamm'"),
    "unknown table": ('[sweep]\nscene = "scene.toml"\n[grid]\n"optimise.lam" = [0.1]\n', "'optimise'"),
    "empty grid": ('[sweep]\nscene = "scene.toml"\nseeds = [0]\n', "nothing to run"),
    "grid key without values": ('[sweep]\nscene = "scene.toml"\n[grid]\n"optimize.lam" = []\n', "empty"),
    "wrong type": ('[sweep]\nscene = "scene.toml"\n[grid]\n"optimize.lam" = [0.1, "a lot"]\n', "lam"),
    "wrong type in a trial": ('[sweep]\nscene = "scene.toml"\n[[trial]]\n"optimize.steps" = 2.5\n', "steps"),
    "scene not found": ('[sweep]\nscene = "missing.toml"\n[grid]\n"optimize.lam" = [0.1]\n', "not found"),
    "seed as an override": ('[sweep]\nscene = "scene.toml"\n[grid]\n"scene.seed" = [1, 2]\n', "[sweep] seeds"),
    "unknown sweep key": ('[sweep]\nscene = "scene.toml"\ncpus = 2\n[grid]\n"optimize.lam" = [0.1]\n', "'cpus'"),
}


@needs_ray
@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_one_line_exit_2_and_writes_nothing(case, tmp_path, capsys):
    text, words = BAD[case]
    F.write_scene(tmp_path / "s", train=TRAIN)
    sweep = _sweep_file(tmp_path / "s", text)
    out = tmp_path / "out"
    rc, _, err = _run(["sweep", str(sweep), "--out", str(out)], capsys)
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("codesign: error: ") and words in lines[0], err
    assert not out.exists()


@needs_ray
def test_an_address_with_nothing_listening_fails_fast(tmp_path, capsys):
    F.write_scene(tmp_path, train=TRAIN)
    sweep = _sweep_file(tmp_path, '[sweep]\nscene = "scene.toml"\n[grid]\n"optimize.lam" = [0.1]\n')
    out = tmp_path / "out"
    address = f"127.0.0.1:{_free_port()}"
    t0 = time.perf_counter()
    rc, _, err = _run(["sweep", str(sweep), "--out", str(out), "--address", address], capsys)
    assert time.perf_counter() - t0 < 30
    assert rc == 2
    assert err.strip().splitlines() == [err.strip()] and f"--address {address}: nothing is listening" in err, err
    assert not out.exists()


@needs_ray
def test_resume_with_nothing_to_resume_is_bad_input(tmp_path, capsys):
    F.write_scene(tmp_path, train=TRAIN)
    sweep = _sweep_file(tmp_path, '[sweep]\nscene = "scene.toml"\n[grid]\n"optimize.lam" = [0.1]\n')
    rc, _, err = _run(["sweep", str(sweep), "--out", str(tmp_path / "out"), "--resume"], capsys)
    assert rc == 2 and "nothing to resume" in err and not (tmp_path / "out").exists()


def test_without_ray_the_command_says_which_pip_install_brings_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    F.write_scene(tmp_path, train=TRAIN)
    sweep = _sweep_file(tmp_path, '[sweep]\nscene = "scene.toml"\n[grid]\n"optimize.lam" = [0.1]\n')
    rc, _, err = _run(["sweep", str(sweep), "--out", str(tmp_path / "out")], capsys)
    assert rc == 2
    assert err.strip().splitlines() == [f"codesign: error: {NO_RAY}"]
    assert "pip install" in NO_RAY and "ray==" in NO_RAY
    assert not (tmp_path / "out").exists()


def test_the_ray_extra_pins_the_version_the_message_names():
    import tomllib

    from codesign.sweep import RAY_PIN

    project = tomllib.loads((F.REPO / "pyproject.toml").read_text())["project"]
    assert project["optional-dependencies"]["ray"] == [RAY_PIN]
    (everything,) = project["optional-dependencies"]["all"]  # `make test` installs .[all,dev]
    assert "ray" in everything.partition("[")[2].rstrip("]").split(",")
    if HAVE_RAY:
        import ray

        assert ray.__version__ == RAY_PIN.split("==")[1]


# ----------------------------------------------------------------------------------------- Ctrl-C


@needs_ray
@pytest.mark.slow
def test_ctrl_c_cancels_the_trials_and_leaves_none_looking_finished(tmp_path):
    """SIGINT while a long trial runs: exit 130 within seconds, the trial cancelled in summary.json, its folder
    not finished (run.json "running"), Ray shut down (the process ends)."""
    F.write_scene(tmp_path, train=TRAIN)
    sweep = _sweep_file(tmp_path, '[sweep]\nscene = "scene.toml"\n[grid]\n"optimize.steps" = [5000]\n')
    out = tmp_path / "out"
    proc = F.codesign_subprocess(["sweep", str(sweep), "--out", str(out)], cwd=tmp_path, background=True)
    try:
        deadline = time.time() + 180
        trial = None
        while time.time() < deadline and proc.poll() is None:
            runs = list((out / "trials").glob("*/checkpoints/perturbation.pt")) if (out / "trials").exists() else []
            if runs:
                trial = runs[0].parent.parent
                break
            time.sleep(0.5)
        assert trial is not None, proc.stderr.read().decode()[-2000:] if proc.poll() is not None else "no trial started"
        t0 = time.time()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 130, err.decode()[-2000:]
        assert time.time() - t0 < 30
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "interrupted" in err.decode().strip().splitlines()[-1]
    (entry,) = json.loads((out / "summary.json").read_text())
    assert entry["status"] == "cancelled" and entry["id"] == trial.name
    assert json.loads((trial / "run.json").read_text())["status"] == "running"
    assert not trial_finished(trial) and not (trial / "report.html").exists()
