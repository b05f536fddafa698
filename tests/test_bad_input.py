"""Bad input of every kind a user can hand the CLI: a clear one-line error, exit code 2, earlier runs untouched.

Each case builds its defective input in ``tmp_path`` (see :mod:`tests.data_factories`), runs the CLI
in-process (``codesign.cli.main``), and checks: exit code 2; exactly one line on stderr, starting with
``codesign: error:``, naming the file (or key) at fault and saying what is wrong; no traceback; and an earlier
completed run folder (with a sentinel file) byte-for-byte unchanged, whether the failing command targets
another folder, that folder without ``--force``, or that folder with ``--force`` (the new run is staged
beside the old one, so a failed forced run loses nothing).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest
import torch

from codesign import cli
from tests import data_factories as F
from tests._unchecked import unchecked


@pytest.fixture(scope="module")
def base_ckpt(tmp_path_factory) -> Path:
    return F.cached_base_checkpoint(tmp_path_factory)


@dataclass
class Case:
    id: str
    make: Callable[[Path, Path, Path], list[str]]
    """(tmp_path, earlier run folder, base checkpoint) -> argv."""
    expect: tuple[str, ...]
    """Substrings the error line must contain (file / key at fault, what is wrong)."""


def _text(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _scene(tmp: Path, text: str | None = None, **ov) -> str:
    return str(F.write_scene(tmp / "scene", text=text, **ov))


def _optimize(scene: str, out: Path, *extra: str) -> list[str]:
    return ["optimize", scene, "--out", str(out), "-q", *extra]


def _late(card_maker: Callable[[Path], Path]):
    """A bad estimator (read after the base stage): --base skips training; --force onto the earlier run."""

    def make(tmp: Path, earlier: Path, base: Path) -> list[str]:
        card = card_maker(tmp / "est")
        return _optimize(_scene(tmp), earlier, "--force", "--base", str(base), "--estimator", str(card))

    return make


def _onnx_card(model=None, garbage: bool = False, **card_kw):
    def make(folder: Path) -> Path:
        F.write_onnx(folder / "model.onnx", model, garbage=garbage)
        return F.write_card(folder, **card_kw)

    return make


def _mesh_escape(tmp: Path, earlier: Path, base: Path) -> list[str]:
    F.write_mesh_without_uv(tmp / "elsewhere")
    return _optimize(_scene(tmp, object={"mesh": "../elsewhere/box.obj"}), earlier)


def _no_uv(tmp: Path, earlier: Path, base: Path) -> list[str]:
    F.write_mesh_without_uv(tmp / "scene")
    return _optimize(_scene(tmp, object={"mesh": "box.obj"}), earlier)


def _not_utf8(tmp: Path, earlier: Path, base: Path) -> list[str]:
    (tmp / "scene").mkdir()
    (tmp / "scene" / "scene.toml").write_bytes(b"\xff\xfe[scene]\n")
    return _optimize(str(tmp / "scene" / "scene.toml"), earlier)


def _frames_mask(tmp: Path, earlier: Path, base: Path) -> list[str]:
    F.write_frames(tmp / "scene" / "frames", mask_size=20)
    return _optimize(_scene(tmp, frames={"path": "frames"}), earlier, "--force", "--base", str(base))


def _frames_escape(tmp: Path, earlier: Path, base: Path) -> list[str]:
    F.write_frames(tmp / "frames")
    return _optimize(_scene(tmp, frames={"path": "../frames"}), earlier, "--force", "--base", str(base))


def _base_not_ckpt(tmp: Path, earlier: Path, base: Path) -> list[str]:
    (tmp / "fake.pt").write_bytes(b"not a checkpoint")
    return _optimize(_scene(tmp), earlier, "--force", "--base", str(tmp / "fake.pt"))


CASES = [
    # Scene files.
    Case("scene-missing", lambda t, e, b: _optimize(str(t / "nope.toml"), e), ("scene file not found", "nope.toml")),
    Case("scene-bad-toml", lambda t, e, b: _optimize(_scene(t, text="[scene\nname = 1\n"), e),
         ("scene.toml", "invalid TOML", "line 1")),
    Case("scene-not-utf8", _not_utf8, ("scene.toml", "UTF-8")),
    Case("scene-unknown-table", lambda t, e, b: _optimize(_scene(t, bogus={"x": 1}), e),
         ("scene.toml", "unknown table [bogus]", "known:")),
    Case("scene-unknown-key", lambda t, e, b: _optimize(_scene(t, views={"colour": 1}), e),
         ("scene.toml", "[views]", "unknown key 'colour'")),
    Case("scene-wrong-type", lambda t, e, b: _optimize(_scene(t, views={"count": "many"}), e),
         ("scene.toml", "[views].count", "expected an integer")),
    Case("scene-out-of-range", lambda t, e, b: _optimize(_scene(t, views={"count": 1}), e),
         ("scene.toml [views].count: must be >= 2 (got 1)",)),
    Case("scene-out-of-range-unchecked-before", lambda t, e, b: _optimize(_scene(t, optimize={"noise_std": -1.0}), e),
         ("scene.toml [optimize].noise_std: must be >= 0 (got -1.0)",)),
    Case("set-unknown-key", lambda t, e, b: _optimize(_scene(t), e, "--force", "--set", "optimize.nope=1"),
         ("--set 'optimize.nope=1'", "unknown key 'nope' in [optimize]")),
    Case("scene-bad-choice", lambda t, e, b: _optimize(_scene(t, optimize={"mode": "paint"}), e),
         ("scene.toml", "[optimize].mode", "'colour'")),
    Case("scene-wrong-length", lambda t, e, b: _optimize(_scene(t, frames={"resolution": [48]}), e),
         ("scene.toml", "[frames].resolution", "expected 2 values")),
    Case("scene-background-overlap",
         lambda t, e, b: _optimize(_scene(t, frames={"heldout_backgrounds": ["skimage:coffee"]}), e),
         ("scene.toml", "train_backgrounds and heldout_backgrounds")),
    Case("scene-no-budget", lambda t, e, b: _optimize(_scene(t, train={"max_seconds": 0.0, "steps": 0}), e),
         ("scene.toml", "max_seconds or steps")),
    # Meshes.
    Case("mesh-missing", lambda t, e, b: _optimize(_scene(t, object={"mesh": "missing.obj"}), e),
         ("mesh not found", "missing.obj")),
    Case("mesh-without-uv", _no_uv, ("box.obj", "no UV texture")),
    Case("mesh-escapes-scene-folder", _mesh_escape, ("'../elsewhere/box.obj'", "escapes the scene folder", "command line")),
    Case("mesh-not-a-mesh-format", lambda t, e, b: _optimize(_scene(t), e, "--force", "--mesh", str(_text(t / "photo.png", "x"))),
         ("photo.png", ".png is not a mesh format", ".obj", ".glb")),
    Case("mesh-unknown-procedural", lambda t, e, b: _optimize(_scene(t, object={"mesh": "procedural:cube"}), e),
         ("procedural:cube", "procedural:can")),
    # Estimator cards and ONNX files.
    Case("card-missing", lambda t, e, b: _optimize(_scene(t, estimator={"card": "nowhere/card.toml"}), e),
         ("estimator card not found", "nowhere")),
    Case("card-model-missing", _late(lambda f: F.write_card(f, model="missing.onnx")),
         ("card.toml", "estimator.path", "missing.onnx", "not found")),
    Case("card-unknown-key", _late(_onnx_card(F.onnx_identity_model([1, 3, 32, 32]), extra='colour = "red"')),
         ("card.toml", "unknown key estimator.colour")),
    Case("card-bad-layout", _late(_onnx_card(F.onnx_identity_model([1, 3, 32, 32]), input_extra='layout = "CHW"')),
         ("card.toml", "input.layout", "'NCHW'", "'CHW'")),
    Case("card-bad-toml", _late(lambda f: _text(f / "card.toml", "[estimator\n")),
         ("card.toml", "not valid TOML")),
    Case("onnx-garbage-bytes", _late(_onnx_card(garbage=True)), ("card.toml", "model.onnx", "not a readable ONNX file")),
    Case("onnx-wrong-input-rank", _late(_onnx_card(F.onnx_identity_model([1, 3, 32]))),
         ("card.toml", "rejects the card's input", "[1, 3, 32]", "[input] size/layout")),
    Case("onnx-wrong-input-size", _late(_onnx_card(F.onnx_identity_model([1, 3, 64, 64]))),
         ("card.toml", "rejects the card's input", "[1, 3, 64, 64]")),
    Case("onnx-nan-output", _late(_onnx_card(F.onnx_nan_model(32))), ("card.toml", "NaN")),
    Case("detection-card-without-outputs", _late(lambda f: _text(f / "card.toml", (
            '[estimator]\nkind = "torch"\nfactory = "codesign.adapters.zoo_nets:tinydet"\ntask = "detection"\n'
            '[input]\nsize = [128, 128]\n'))),
         ("card.toml", "a detection card needs output.boxes")),
    Case("detection-class-outside-the-model", _late(lambda f: _text(f / "card.toml", (
            '[estimator]\nkind = "torch"\nfactory = "codesign.adapters.zoo_nets:tinydet"\ntask = "detection"\n'
            '[input]\nsize = [128, 128]\n[output]\nboxes = 0\nscores = 1\nchannel = 3\n'))),
         ("card.toml", "output.channel = 3", "one class per box")),
    Case("loss-the-task-cannot-take", lambda t, e, b: _optimize(_scene(t, estimator={"card": "zoo:tinydet_miss"},
                                                                     optimize={"steps": 3, "loss": "bce"}), e, "--force"),
         ("optimize.loss = 'bce'", "detection", "det")),
    Case("extra-not-installed", _late(lambda f: _text(f / "card.toml", (
            '[estimator]\nkind = "onnx"\npackage = "codesign_no_such_extra"\ninstall = "pip install \'codesign[realmodels]\'"\n'
            'path = "models/m.onnx"\ntask = "segmentation"\n[input]\nsize = [32, 32]\n'))),
         ("card.toml", "'codesign_no_such_extra' is not installed", "pip install 'codesign[realmodels]'")),
    # Frames and checkpoints.
    Case("frames-wrong-mask-size", _frames_mask, ("frames.json", "h0", "mask", "20x20", "32x32")),
    Case("frames-escape-scene-folder", _frames_escape, ("frames folder", "escapes the scene folder")),
    Case("base-not-a-checkpoint", _base_not_ckpt, ("fake.pt",)),
    # Datasets for codesign train.
    Case("transforms-missing-frames", lambda t, e, b: ["train", str(F.write_transforms_dataset(t / "ds", drop="frames")), "--out", str(e)],
         ("transforms.json", "missing key 'frames'")),
    Case("transforms-missing-pose", lambda t, e, b: ["train", str(F.write_transforms_dataset(t / "ds", drop="transform_matrix")), "--out", str(e)],
         ("transforms.json", "frame 0", "transform_matrix")),
    Case("transforms-non-finite-pose", lambda t, e, b: ["train", str(F.write_transforms_dataset(t / "ds", bad_pose=True)), "--out", str(e)],
         ("transforms.json", "frame 0", "NaN or inf")),
    Case("transforms-inconsistent-sizes", lambda t, e, b: ["train", str(F.write_transforms_dataset(t / "ds", odd_size=True)), "--out", str(e)],
         ("transforms.json", "002.png", "9x8", "8x8")),
    Case("transforms-invalid-json", lambda t, e, b: ["train", str(_text(t / "ds" / "transforms.json", "{")), "--out", str(e)],
         ("transforms.json", "invalid JSON")),
    Case("llff-wrong-shape", lambda t, e, b: ["train", str(F.write_llff(t / "llff", columns=15)), "--out", str(e)],
         ("poses_bounds.npy", "(N, 17)", "(3, 15)")),
    Case("llff-depth-prior-without-depths", lambda t, e, b: ["train", str(F.write_llff(t / "llff")), "--out", str(e),
                                                            "--set", "train.depth_prior_weight=1"],
         ("train.depth_prior_weight = 1", "depth maps", "llff")),
    Case("train-source-unknown", lambda t, e, b: ["train", str(t), "--out", str(e)],
         ("not a scene file", "transforms.json", "poses_bounds.npy")),
    # Run folders and options.
    Case("out-exists", lambda t, e, b: _optimize(_scene(t), e), ("already exists", "--resume", "--force")),
    Case("resume-nothing", lambda t, e, b: _optimize(_scene(t), t / "fresh", "--resume"), ("nothing to resume", "fresh")),
    Case("force-and-resume", lambda t, e, b: _optimize(_scene(t), e, "--force", "--resume"), ("--force and --resume",)),
    Case("out-is-a-file", lambda t, e, b: _optimize(_scene(t), e / "metrics.json", "--force"), ("metrics.json", "not a folder")),
    Case("unknown-option", lambda t, e, b: _optimize(_scene(t), e, "--bogus"), ("--bogus",)),
    Case("evaluate-not-a-run", lambda t, e, b: ["evaluate", str(e)], ("not a completed codesign run", "config.toml")),
    Case("crosscheck-not-a-run", lambda t, e, b: ["crosscheck", str(e)], ("not a completed codesign optimize run",)),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_exit_2_and_leaves_earlier_runs(case: Case, tmp_path, base_ckpt, capsys):
    earlier = F.earlier_run(tmp_path / "earlier")
    before = F.tree_digest(earlier)
    argv = case.make(tmp_path, earlier, base_ckpt)
    capsys.readouterr()
    rc = cli.main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, f"exit code {rc}, stderr: {err}"
    assert len(lines) == 1, f"expected one line on stderr, got: {err}"
    assert lines[0].startswith("codesign: error: "), lines[0]
    assert "Traceback" not in err
    for s in case.expect:
        assert s in lines[0], f"{s!r} not in {lines[0]!r}"
    assert F.tree_digest(earlier) == before, "a failing command changed an earlier run folder"


def test_mesh_outside_scene_folder_is_accepted_from_the_cli(tmp_path, capsys):
    """The escape check guards scene files only: the same path given with --mesh gets past it (to the UV check)."""
    F.write_mesh_without_uv(tmp_path / "elsewhere")
    scene = _scene(tmp_path, object={"mesh": "../elsewhere/box.obj"})
    rc = cli.main(_optimize(scene, tmp_path / "out", "--mesh", str(tmp_path / "elsewhere" / "box.obj")))
    err = capsys.readouterr().err
    assert rc == 2
    assert "escapes" not in err and "no UV texture" in err
    assert not (tmp_path / "out").exists()


def test_bad_estimator_is_refused_before_any_output_is_written(tmp_path, base_ckpt, capsys):
    F.write_onnx(tmp_path / "est" / "model.onnx", garbage=True)
    card = F.write_card(tmp_path / "est")
    out = tmp_path / "out"
    rc = cli.main(_optimize(_scene(tmp_path), out, "--base", str(base_ckpt), "--estimator", str(card)))
    assert rc == 2 and "not a readable ONNX file" in capsys.readouterr().err
    assert not out.exists(), f"a run that failed on its estimator left {sorted(p.name for p in out.iterdir())}"


# ---------------------------------------------------------------------------------- no CLI path: the library


@pytest.fixture(scope="module")
def estimator(tmp_path_factory):
    from codesign.adapters.registry import load_estimator

    folder = tmp_path_factory.mktemp("est")
    F.write_onnx(folder / "model.onnx", F.onnx_identity_model([1, 3, 32, 32]))
    return load_estimator(F.write_card(folder))


@pytest.mark.parametrize("images, expect", [
    (torch.rand(2, 32, 32), "(B, 3, H, W)"),           # no channel axis
    (torch.rand(1, 4, 32, 32), "(B, 3, H, W)"),        # RGBA
    (torch.rand(1, 32, 32, 3), "(B, 3, H, W)"),        # channels-last
    ((torch.rand(1, 3, 32, 32) * 255).to(torch.uint8), "dtype"),
    (torch.rand(0, 3, 32, 32), "too small"),
])
def test_wrong_images_given_to_an_estimator(estimator, images, expect):
    with unchecked(), pytest.raises(ValueError) as info:
        estimator(images)
    msg = str(info.value)
    assert "\n" not in msg and "card.toml" in msg and expect in msg


def test_estimator_accepts_any_image_size(estimator):
    """The adapter resizes to the card's input size: a 48x40 image gives a 48x40 probability map."""
    prob = estimator(torch.rand(2, 3, 40, 48))
    assert prob.shape == (2, 40, 48) and torch.isfinite(prob).all()
