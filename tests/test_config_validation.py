"""Scene configs validate themselves (pydantic dataclasses) and every key reaches the command line.

* Every key of every table has its type checked, every numeric key a range, every choice its options; a bad
  value is one ``InputError`` line naming the file, the table and the key, and the CLI exits 2 having written
  nothing to ``--out``.
* ``--set TABLE.KEY=VALUE`` (:func:`codesign.config.parse_set`) sets any key on ``optimize``, ``train`` and
  ``synth``; the named options (``--steps``, ...) win over it; both win over the scene file and the preset.
* Presets are data: code reads the keys a preset sets (``optimize.max_train_frames``, ``norm_reduce``), never
  the preset's name.
* ``--help`` of those commands and ``codesign keys`` list every key with its type, default and docstring.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Literal, get_args, get_origin

import pytest

from codesign import cli
from codesign.config import (
    PRESETS,
    TABLES,
    OptimizeCfg,
    config_from_dict,
    dotted_overrides,
    load_config,
    parse_set,
)
from codesign.errors import InputError
from tests import data_factories as F


def _run(argv, capsys) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _one_error_line(rc: int, err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, f"exit code {rc}, stderr: {err}"
    assert len(lines) == 1 and lines[0].startswith("codesign: error: ") and "Traceback" not in err, err
    return lines[0]


# ------------------------------------------------------------------------------ bad values, via the CLI

BAD_SCENES = [
    ("unknown-key", {"optimize": {"nope": 1}}, ("scene.toml", "[optimize]", "unknown key 'nope'", "known: preset")),
    ("wrong-type", {"optimize": {"lam": "big"}}, ("scene.toml [optimize].lam: expected a number, got 'big'",)),
    ("negative-lam", {"optimize": {"lam": -0.3}}, ("scene.toml [optimize].lam: must be >= 0 (got -0.3)",)),
    ("unknown-preset", {"optimize": {"preset": "seed999"}},
     ("scene.toml [optimize].preset: must be one of 'default' or 'seed001' (got 'seed999')",)),
    # Keys the hand-written checks never looked at.
    ("noise-std", {"optimize": {"noise_std": -1}}, ("scene.toml [optimize].noise_std: must be >= 0 (got -1)",)),
    ("contrast", {"optimize": {"contrast": 1.0}}, ("scene.toml [optimize].contrast: must be < 1 (got 1.0)",)),
    ("white-balance", {"optimize": {"white_balance": -0.05}}, ("[optimize].white_balance: must be >= 0",)),
    ("lambdas-item", {"optimize": {"lambdas": [0.1, -1.0]}}, ("[optimize].lambdas[1]: must be >= 0 (got -1.0)",)),
    ("light-name", {"crosscheck": {"lights": ["uniform", "sun"]}}, ("[crosscheck].lights[1]", "'key_warm'", "'sun'")),
    ("not-finite", {"views": {"distance": float("inf")}}, ("[views].distance: must be a finite number (got inf)",)),
    ("bool-for-int", {"scene": {"seed": True}}, ("[scene].seed: expected an integer, got true",)),
    ("far-before-near", {"frames": {"distance": [0.5, 0.3]}},
     ("[frames].distance: must be [near, far] with 0 < near <= far (got [0.5, 0.3])",)),
    ("refine-steps", {"train": {"refine_poses_steps": 2}},
     ("[train].refine_poses_steps: must be 0 (the recipe's own) or at least 4 (got 2)",)),
    ("refine-recipe", {"train": {"refine_poses_recipe": "barf"}}, ("[train].refine_poses_recipe", "'staged'", "'barf'")),
]


@pytest.mark.parametrize("tables, expect", [c[1:] for c in BAD_SCENES], ids=[c[0] for c in BAD_SCENES])
def test_a_bad_scene_value_is_one_line_naming_file_table_and_key(tables, expect, tmp_path, capsys):
    scene = F.write_scene(tmp_path / "s", **tables)
    out = tmp_path / "out"
    line = _one_error_line(*_run(["optimize", scene, "--out", out, "-q"], capsys)[::2])
    for s in expect:
        assert s in line, f"{s!r} not in {line!r}"
    assert str(scene) in line
    assert not out.exists()


BAD_SETS = [
    ("unknown-dotted-key", ["--set", "optimize.nope=1"], ("--set 'optimize.nope=1'", "unknown key 'nope' in [optimize]")),
    ("unknown-table", ["--set", "optimise.lam=1"], ("unknown table 'optimise'", "known: scene")),
    ("no-equals", ["--set", "optimize.lam"], ("--set 'optimize.lam'", "expected TABLE.KEY=VALUE")),
    ("no-table", ["--set", "lam=0.3"], ("--set 'lam=0.3'", "expected TABLE.KEY")),
    ("wrong-type", ["--set", "optimize.steps=many"],
     ("scene.toml [optimize].steps (from the command line): expected an integer, got 'many'",)),
    ("out-of-range", ["--set", "optimize.noise_std=-1"], ("[optimize].noise_std (from the command line): must be >= 0",)),
    ("bad-list", ["--set", "frames.resolution=[64]"], ("[frames].resolution (from the command line)", "expected 2 values")),
]


@pytest.mark.parametrize("command", ["optimize", "train", "synth"])
@pytest.mark.parametrize("argv, expect", [c[1:] for c in BAD_SETS], ids=[c[0] for c in BAD_SETS])
def test_a_bad_set_item_is_exit_2_with_one_line(command, argv, expect, tmp_path, capsys):
    scene = F.write_scene(tmp_path / "s")
    out = tmp_path / "out"
    line = _one_error_line(*_run([command, scene, "--out", out, *argv], capsys)[::2])
    for s in expect:
        assert s in line, f"{s!r} not in {line!r}"
    assert not out.exists()


def test_a_png_given_as_mesh_names_the_formats_that_load(tmp_path, capsys):
    png = tmp_path / "some.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(32))
    out = tmp_path / "out"
    line = _one_error_line(*_run(["optimize", F.write_scene(tmp_path / "s"), "--mesh", png, "--out", out], capsys)[::2])
    assert "some.png" in line and "not a mesh format" in line
    for fmt in (".obj", ".glb", ".gltf", ".ply"):
        assert fmt in line
    assert not out.exists()


def test_a_mesh_file_trimesh_cannot_parse_is_bad_input(tmp_path, capsys):
    obj = tmp_path / "broken.obj"
    obj.write_text("v 1 2\nf 1 2 3 4\n")
    line = _one_error_line(*_run(["synth", F.write_scene(tmp_path / "s"), "--mesh", obj, "--out", tmp_path / "o"],
                                 capsys)[::2])
    assert "broken.obj" in line and "cannot be read as OBJ" in line


# ------------------------------------------------------------------------------ every key is checked


def _fields(table: str):
    return TABLES[table].__pydantic_fields__.items()


def _wrong_type(annotation):
    """A TOML value of the wrong type for a key."""
    if get_origin(annotation) is tuple:
        return "not a list"
    if get_origin(annotation) is Literal:
        return "not-a-choice"
    if annotation is str:
        return 3
    if annotation is bool:
        return "yes"
    return "3"  # a number written as a string


ALL_KEYS = [(t, k) for t in TABLES for k, _ in _fields(t)]


@pytest.mark.parametrize("table, key", ALL_KEYS, ids=[f"{t}.{k}" for t, k in ALL_KEYS])
def test_every_key_refuses_a_value_of_the_wrong_type(table, key):
    info = TABLES[table].__pydantic_fields__[key]
    with pytest.raises(InputError) as e:
        config_from_dict({table: {key: _wrong_type(info.annotation)}}, source="x.toml")
    assert str(e.value).startswith(f"x.toml [{table}].{key}: ") and "\n" not in str(e.value)


NUMERIC = [(t, k) for t, k in ALL_KEYS if TABLES[t].__pydantic_fields__[k].annotation in (int, float)]


def test_every_numeric_key_has_a_range():
    """A key added without bounds fails here: say what values it takes (Field(ge=...), ...)."""
    unbounded = [f"{t}.{k}" for t, k in NUMERIC
                 if not any(hasattr(m, a) for m in TABLES[t].__pydantic_fields__[k].metadata for a in ("ge", "gt", "le", "lt"))]
    assert len(NUMERIC) > 40 and unbounded == []


def test_unknown_tables_and_the_source_field_are_refused():
    for raw in ({"bogus": {}}, {"source": "/etc"}):
        with pytest.raises(InputError, match=r"x.toml: unknown table \[\w+\] \(known: scene, object"):
            config_from_dict(raw, source="x.toml")
    with pytest.raises(InputError, match=r"\[views\] must be a table, got 3"):
        config_from_dict({"views": 3})


def test_configs_stay_frozen_dataclasses_that_replace_validates():
    cfg = config_from_dict({})
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.optimize.lam = 1.0  # type: ignore[misc]
    assert dataclasses.replace(cfg.optimize, lam=0.5).lam == 0.5
    with pytest.raises(ValueError, match="lam"):  # code that builds a bad config is a bug (not InputError)
        dataclasses.replace(cfg.optimize, lam=-1.0)
    assert {f.name for f in dataclasses.fields(cfg)} == {*TABLES, "source"}


def test_the_config_knows_the_crosscheck_lights():
    from codesign.config import LightName
    from codesign.crosscheck.mitsuba import LIGHTS

    assert get_args(LightName) == LIGHTS


# ------------------------------------------------------------------------------ presets are data


def test_presets_set_keys_and_explicit_keys_win():
    assert set(PRESETS) == set(get_args(TABLES["optimize"].__pydantic_fields__["preset"].annotation))
    for values in PRESETS.values():
        assert set(values) <= {f.name for f in dataclasses.fields(OptimizeCfg)}
    seed = config_from_dict({"optimize": {"preset": "seed001"}}).optimize
    assert (seed.max_train_frames, seed.norm_reduce, seed.steps, seed.lr) == (1, "norm", 1000, 0.75)
    mine = config_from_dict({"optimize": {"preset": "seed001", "steps": 20}},
                            overrides=parse_set(["optimize.max_train_frames=0"])).optimize
    assert (mine.steps, mine.max_train_frames, mine.lr) == (20, 0, 0.75)
    default = config_from_dict({}).optimize
    assert (default.max_train_frames, default.norm_reduce) == (0, "rms")


def test_the_budget_reads_norm_reduce_not_the_preset_name():
    import torch

    from codesign.pipeline import make_budget
    from codesign.scene import Scene

    def reduce(ov):
        scene = Scene(cfg=config_from_dict({}, overrides=ov), mesh=None, aabb=torch.zeros(2, 3), mesh_path="", card_path=None)
        return make_budget(scene).terms["norm"].reduce

    assert reduce({}) == "rms"
    assert reduce({"optimize": {"preset": "seed001"}}) == "norm"
    assert reduce(parse_set(["optimize.norm_reduce=norm"])) == "norm"  # no preset named


@pytest.mark.parametrize("argv, n", [([], 3), (["--preset", "seed001"], 1), (["--set", "optimize.max_train_frames=2"], 2)])
def test_the_optimisation_frames_follow_max_train_frames(argv, n, tmp_path, monkeypatch, capsys):
    from codesign import pipeline

    class _Stop(Exception):
        pass

    said: list[str] = []
    monkeypatch.setattr(pipeline, "load_scene_estimator", lambda scene: object())
    monkeypatch.setattr(pipeline, "_task_loss", lambda *a: None)
    monkeypatch.setattr(pipeline, "_stage_base", lambda scene, run, ckpt, quiet: (None, None))
    monkeypatch.setattr(pipeline, "_say", lambda quiet, msg: said.append(msg))
    monkeypatch.setattr(pipeline, "heldout_scores", lambda *a, **k: (_ for _ in ()).throw(_Stop()))
    scene = F.write_scene(tmp_path / "s", frames={"per_background": 3})
    with pytest.raises(_Stop):
        cli.main(["--debug", "optimize", str(scene), "--out", str(tmp_path / "o"), *argv])
    assert f"{n} optimisation frames, 3 held-out frames" in said


# ------------------------------------------------------------------------------ --set reaches the config


def test_parse_set_reads_toml_values_else_bare_strings():
    got = parse_set(["optimize.lam=0.3", "optimize.steps=7", "optimize.use_cache=false", "frames.resolution=[640, 480]",
                     'frames.target_mask="text:3"', "optimize.mode=both", "frames.path=a=b", "scene.name=two words",
                     "frames.path=", "optimize.lam=1e-3", "estimator.card=zoo:tinydet_miss", "object.mesh=true"])
    assert got == {"optimize": {"lam": 1e-3, "steps": 7, "use_cache": False, "mode": "both"},
                   "frames": {"resolution": [640, 480], "target_mask": "text:3", "path": ""},
                   "scene": {"name": "two words"}, "estimator": {"card": "zoo:tinydet_miss"},
                   "object": {"mesh": "true"}}
    assert parse_set(None) == {} and parse_set([]) == {}


def test_dotted_overrides_for_code_that_holds_dotted_keys():
    assert dotted_overrides({"optimize.lam": 0.3, "train.steps": 5, "optimize.steps": 2}) == {
        "optimize": {"lam": 0.3, "steps": 2}, "train": {"steps": 5}}
    with pytest.raises(InputError, match="unknown key 'nope' in \\[train\\]"):
        dotted_overrides({"train.nope": 1})
    with pytest.raises(InputError, match="expected TABLE.KEY"):
        dotted_overrides({"lam": 1})


def test_set_changes_the_resolved_config_a_run_writes(tmp_path, capsys):
    """codesign synth (seconds on the tiny scene) writes the resolved config: --set values are in it."""
    scene = F.write_scene(tmp_path / "s")
    out = tmp_path / "run"
    rc, _, err = _run(["synth", scene, "--out", out, "--set", "optimize.steps=3", "--set", "views.count=6",
                       "--set", "frames.resolution=[64, 48]", "--set", "optimize.mode=both"], capsys)
    assert rc == 0, err
    written = tomllib.loads((out / "config.toml").read_text())
    assert written["optimize"]["steps"] == 3 and written["optimize"]["mode"] == "both"
    assert written["views"]["count"] == 6 and written["frames"]["resolution"] == [64, 48]
    assert load_config(scene).optimize.steps == 3  # tiny_tables' own value ...
    cfg = load_config(out / "config.toml")  # ... and the run reruns with what was set
    assert (cfg.views.count, cfg.frames.resolution) == (6, (64, 48))


def test_named_options_win_over_set_and_both_over_the_scene_and_preset(tmp_path, capsys, monkeypatch):
    from codesign import pipeline

    seen = {}
    monkeypatch.setattr(pipeline, "run_optimize", lambda scene, **kw: seen.update(kw) or Path("r.html"))
    scene = F.write_scene(tmp_path / "s", optimize={"steps": 3, "lam": 0.2})
    argv = ["optimize", scene, "--preset", "seed001", "--set", "optimize.steps=9", "--steps", "5",
            "--set", "optimize.lam=0.05", "--set", "scene.seed=4", "--seed", "6", "--set", "train.max_seconds=1"]
    rc, _, err = _run(argv, capsys)
    assert rc == 0, err
    cfg = load_config(scene, seen["overrides"].tables)
    assert cfg.optimize.steps == 5 and cfg.scene.seed == 6  # the named options
    assert cfg.optimize.lam == 0.05 and cfg.train.max_seconds == 1.0  # --set over the scene file
    assert cfg.optimize.lr == 0.75 and cfg.optimize.max_train_frames == 1  # the preset fills what nobody set


# ------------------------------------------------------------------------------ the key list


@pytest.mark.parametrize("command, tables", [("optimize", tuple(TABLES)), ("train", ("scene", "object", "views", "train")),
                                             ("synth", ("scene", "object", "views", "frames"))])
def test_help_lists_every_key_the_command_reads(command, tables, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "250")
    rc, out, err = _run([command, "--help"], capsys)
    assert rc == 0 and err == ""
    assert "--set" in out and "TABLE.KEY=VALUE" in out
    for table in TABLES:
        for key, info in _fields(table):
            assert (f"{table}.{key}  (" in out) == (table in tables), f"{table}.{key} in {command} --help"
    if "optimize" in tables:
        assert "optimize.lam  (float >= 0, default 0.01)  λ: weight of the perturbation's norm" in out
        assert "[optimize]" in out  # table headers survive rich markup


def test_keys_command_prints_every_key_with_its_docstring(capsys):
    rc, out, _ = _run(["keys"], capsys)
    assert rc == 0
    for table in TABLES:
        assert f"[{table}]" in out
        for key, _ in _fields(table):
            assert f"  {table}.{key}  (" in out
    rc, out, _ = _run(["keys", "optimize", "--full"], capsys)
    assert rc == 0 and "[scene]" not in out
    assert "soft in the IoU" in " ".join(out.split())  # the end of optimize.loss's docstring: all of it is printed
    line = _one_error_line(*_run(["keys", "optimise"], capsys)[::2])
    assert "unknown table 'optimise'" in line


def test_rays_left_at_zero_follow_the_scene_model():
    from codesign.config import OBJECT_RAYS, WHOLE_SCENE_RAYS, config_from_dict

    tc = config_from_dict({}, source="").train
    assert (tc.batch_rays, tc.n_samples) == (0, 0)
    assert tc.rays(False) == OBJECT_RAYS == (2048, 64) and tc.rays(True) == WHOLE_SCENE_RAYS == (512, 128)
    set_ = config_from_dict({"train": {"batch_rays": 300, "n_samples": 24}}, source="").train
    assert set_.rays(False) == set_.rays(True) == (300, 24)
    with pytest.raises(InputError, match="n_samples must be 0 .* or at least 2"):
        config_from_dict({"train": {"n_samples": 1}}, source="scene.toml")
