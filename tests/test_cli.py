"""The command line: --help for every command, the exit-code contract, and an end-to-end optimize smoke run.

Exit codes: 0 success; 2 bad input (one line on stderr starting ``codesign: error:``, no traceback); 1 an
internal error (one line naming the exception, pointing at ``--debug``). The smoke test runs
``codesign optimize`` (in this process: the console script in a subprocess has its own test) on a tiny scene
(48x48 frames, 3 co-design steps, no Mitsuba) with a base-field checkpoint that needs no training (``--base``),
and checks the run folder a user reads; the resume test continues a copy of that run.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
import torch

from codesign import cli
from codesign.config import load_config
from tests import data_factories as F

COMMANDS = ["optimize", "train", "evaluate", "crosscheck", "synth", "bench", "photos2dataset", "keys"]


def _run(argv, capsys) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize("command", COMMANDS)
def test_help_for_each_command(command, capsys):
    rc, out, err = _run([command, "--help"], capsys)
    assert rc == 0 and err == ""
    assert "Usage:" in out and command in out and "--help" in out
    doc = cli.app.registered_commands[COMMANDS.index(command)].callback.__doc__.split()[0]
    assert doc in out  # the command's docstring is its help


def test_root_help_lists_every_command(capsys):
    rc, out, err = _run(["--help"], capsys)
    assert rc == 0
    for command in COMMANDS:
        assert command in out
    assert "--debug" in out


def test_console_script_and_module_in_a_subprocess(tmp_path):
    """The installed entry point: --help exits 0; a missing scene exits 2 with one line and no traceback."""
    res = F.codesign_subprocess(["--help"], cwd=tmp_path, timeout=120)
    assert res.returncode == 0 and "optimize" in res.stdout
    res = F.codesign_subprocess(["optimize", "missing.toml", "--out", str(tmp_path / "out")], cwd=tmp_path, timeout=120)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert lines == [f"codesign: error: scene file not found: missing.toml"], res.stderr
    assert not (tmp_path / "out").exists()


def test_usage_errors_are_exit_2(capsys):
    for argv in (["optimize"], ["optimize", "a.toml", "--steps", "many"], ["no-such-command"]):
        rc, out, err = _run(argv, capsys)
        assert rc == 2, argv
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("codesign: error: ") and "Traceback" not in err, (argv, err)


def test_no_arguments_prints_help_without_an_empty_error(capsys):
    rc, out, err = _run([], capsys)
    assert "Usage:" in out
    assert "codesign: error:" not in err


def test_internal_error_is_exit_1_with_one_line(monkeypatch, tmp_path, capsys):
    from codesign import pipeline

    def crash(*a, **k):
        raise RuntimeError("something broke inside\nsecond line")

    monkeypatch.setattr(pipeline, "run_optimize", crash)
    rc, out, err = _run(["optimize", "x.toml", "--out", str(tmp_path / "o")], capsys)
    assert rc == 1
    assert err.strip().splitlines() == [
        "codesign: internal error: RuntimeError: something broke inside (rerun with --debug for the traceback)"]
    with pytest.raises(RuntimeError, match="something broke"):
        cli.main(["--debug", "optimize", "x.toml", "--out", str(tmp_path / "o")])


def test_ctrl_c_inside_a_command_is_exit_130(monkeypatch, tmp_path, capsys):
    """Ctrl-C during a run exits 130 with the line saying --resume continues (typer returns 130 instead of
    raising, and main() passed 0 on)."""
    from codesign import pipeline

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "run_optimize", interrupted)
    rc, out, err = _run(["optimize", "x.toml", "--out", str(tmp_path / "o")], capsys)
    assert rc == 130
    assert "interrupted (rerun with --resume to continue)" in err


@pytest.mark.parametrize("exc", [ValueError("shapes (3,) and (4,) not aligned"), FileNotFoundError("cache/x.bin")])
def test_a_value_error_inside_a_command_is_internal_exit_1(exc, monkeypatch, tmp_path, capsys):
    """Only validated user input (InputError) is exit 2: a ValueError from deep inside (a shape bug in torch or
    numpy) or a FileNotFoundError of ours is a bug, exit 1, one line pointing at --debug."""
    from codesign import pipeline

    def crash(*a, **k):
        raise exc

    monkeypatch.setattr(pipeline, "load_scene", crash)  # inside the real run_optimize
    out = tmp_path / "o"
    rc, _, err = _run(["optimize", str(F.write_scene(tmp_path / "s")), "--out", str(out)], capsys)
    assert rc == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"codesign: internal error: {type(exc).__name__}: ")
    assert lines[0].endswith("(rerun with --debug for the traceback)") and not out.exists()
    with pytest.raises(type(exc)):
        cli.main(["optimize", str(tmp_path / "s" / "scene.toml"), "--out", str(out), "--debug"])


def test_input_errors_of_every_kind_are_exit_2(monkeypatch, tmp_path, capsys):
    from codesign import pipeline
    from codesign.errors import InputError, MissingInputError

    for exc in (InputError("card.toml: input.layout must be one of ..."), MissingInputError("frames.json does not exist")):
        monkeypatch.setattr(pipeline, "run_optimize", lambda *a, _e=exc, **k: (_ for _ in ()).throw(_e))
        rc, _, err = _run(["optimize", "s.toml", "--out", str(tmp_path / "o")], capsys)
        assert rc == 2 and err.strip() == f"codesign: error: {exc}"


def test_debug_shows_the_traceback_of_bad_input(tmp_path):
    with pytest.raises(ValueError, match="scene file not found"):
        cli.main(["--debug", "optimize", str(tmp_path / "missing.toml")])


def test_cli_options_override_the_scene(tmp_path, capsys, monkeypatch):
    """--seed/--steps/--train-seconds/--no-crosscheck reach the config; --mesh/--estimator are CLI paths."""
    from codesign import pipeline

    seen = {}
    monkeypatch.setattr(pipeline, "run_optimize", lambda scene, **kw: seen.update(kw) or Path("r.html"))
    rc, out, err = _run(["optimize", "s.toml", "--seed", "3", "--steps", "7", "--train-seconds", "2.5",
                         "--no-crosscheck", "--mesh", "m.obj", "--estimator", "zoo:x", "--force"], capsys)
    assert rc == 0, err
    assert seen["overrides"].tables == {"scene": {"seed": 3}, "optimize": {"steps": 7}, "train": {"max_seconds": 2.5},
                                        "crosscheck": {"enabled": False}}
    assert seen["overrides"].paths == {"mesh": "m.obj", "estimator": "zoo:x"} and seen["force"] is True


# ------------------------------------------------------------------------------------------ smoke test


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory) -> dict:
    """``codesign optimize SCENE --out RUN --base BASE --quiet`` on the tiny scene, run once for the module:
    the scene, the run folder, the exit code and what it printed."""
    import contextlib
    import io

    base = F.cached_base_checkpoint(tmp_path_factory)
    root = tmp_path_factory.mktemp("smoke")
    scene = F.write_scene(root / "scene")
    out = root / "run"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = cli.main(["optimize", str(scene), "--out", str(out), "--base", str(base), "--quiet"])
    return {"scene": scene, "out": out, "base": base, "rc": rc, "stdout": stdout.getvalue(), "stderr": stderr.getvalue()}


@pytest.mark.slow
def test_optimize_smoke_run_folder(smoke_run):
    scene, out = smoke_run["scene"], smoke_run["out"]
    assert smoke_run["rc"] == 0, smoke_run["stderr"][-3000:]
    assert smoke_run["stdout"].strip() == f"report: {out / 'report.html'}"

    # The resolved config reruns as a scene file.
    cfg = load_config(out / "config.toml")
    assert cfg.optimize.steps == 3 and cfg.frames.resolution == (48, 48)
    m = json.loads((out / "metrics.json").read_text())
    for key in ("heldout.before.iou", "heldout.after.iou", "heldout.before.mean_prob", "heldout.after.mean_prob",
                "change.delta_e2000.mean", "change.delta_e2000.p95", "timing.optimize_s"):
        node = m
        for part in key.split("."):
            assert part in node, f"metrics.json has no {key}"
            node = node[part]
        assert isinstance(node, float) and node == node, f"{key} = {node!r}"
    assert 0.0 <= m["heldout"]["after"]["iou"] <= 1.0 and m["change"]["delta_e2000"]["mean"] >= 0.0
    assert m["optimize"]["steps"] == 3
    assert json.loads((out / "run.json").read_text())["status"] == "complete"
    assert sorted(p.name for p in (out / "images").glob("heldout_00_*.png")) == [
        "heldout_00_after.png", "heldout_00_baked.png", "heldout_00_before.png",
        "heldout_00_prob_after.png", "heldout_00_prob_baked.png", "heldout_00_prob_before.png"]
    assert {"baked.obj", "texture.png", "texture_before.png"} <= {p.name for p in (out / "texture").iterdir()}
    pert = torch.load(out / "checkpoints" / "perturbation.pt", map_location="cpu", weights_only=True)
    assert pert["step"] == 3
    html = (out / "report.html").read_text()
    assert html.startswith("<!DOCTYPE html>") or html.lstrip().lower().startswith("<!doctype html>")
    assert "data:image/png;base64," in html
    # Rerunning into the finished folder is refused and leaves it alone.
    digest = F.tree_digest(out)
    assert cli.main(["optimize", str(scene), "--out", str(out), "-q"]) == 2
    assert F.tree_digest(out) == digest


# ------------------------------------------------------------------------------- bugs found by the suite


def test_metric_names_survive_metrics_json(tmp_path):
    from codesign.pipeline import change_size
    from codesign.runfolder import RunFolder

    before = torch.rand(1, 8, 8, 3)
    masks = torch.ones(1, 8, 8)
    flat = change_size(before, (before + 0.1).clamp(0, 1), masks)
    run = RunFolder.open(tmp_path / "run")
    m = run.update_metrics(flat)
    node = m["change"]["delta_e2000"]
    assert set(node) == {k.split(".", 2)[2] for k in flat if k.startswith("change.delta_e2000.")}


@pytest.mark.slow
def test_optimize_with_an_empty_base_field_completes(tmp_path, tmp_path_factory, capsys):
    """An under-trained base NeRF (no opaque pixel) is a poor result, not bad input: the run completes and the
    bake-vs-NeRF figure is missing (null) rather than the command failing after all the work."""
    base = F.cached_base_checkpoint(tmp_path_factory, density_bias=-30.0)
    scene = F.write_scene(tmp_path / "scene", optimize={"steps": 1})
    out = tmp_path / "run"
    rc, _, err = _run(["optimize", str(scene), "--out", str(out), "--base", str(base), "-q"], capsys)
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["bake"]["psnr_vs_nerf"] is None and m["heldout"]["after"]["iou"] is not None
    assert (out / "report.html").is_file()


def test_a_run_resumed_after_its_last_step_keeps_its_metrics(tmp_path, smoke_run):
    """Resuming a run whose co-design already finished re-uses its checkpoint; the metrics it reports about the
    co-design (steps, variants) are those of the run, not of a loop that did not run."""
    import shutil

    assert smoke_run["rc"] == 0, smoke_run["stderr"][-3000:]
    out = tmp_path / "run"
    shutil.copytree(smoke_run["out"], out)  # the smoke run's folder, finished: resumed here, left alone there
    args = ["optimize", str(smoke_run["scene"]), "--out", str(out), "--base", str(smoke_run["base"]), "-q"]
    first = json.loads((out / "metrics.json").read_text())["optimize"]
    assert first["variants"] >= 1
    assert cli.main([*args, "--resume"]) == 0
    again = json.loads((out / "metrics.json").read_text())["optimize"]
    assert again["steps"] == first["steps"] and again["variants"] == first["variants"]


def test_debug_is_accepted_after_the_subcommand(tmp_path):
    """--debug anywhere on the line shows the error with its traceback (it propagates here) instead of being an
    unknown option of the subcommand; without it the same error is one line and exit 2."""
    argv = ["optimize", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]
    with pytest.raises((FileNotFoundError, ValueError), match="missing.toml"):
        cli.main([*argv, "--debug"])
    assert cli.main(argv) == 2
