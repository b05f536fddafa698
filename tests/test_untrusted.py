"""Untrusted files: checkpoints cannot run code, scene files cannot reach outside their folder.

* A source scan of ``codesign/**/*.py``: every ``torch.load`` passes ``weights_only=True``; no ``pickle`` /
  ``marshal`` / ``shelve`` loading, no ``eval``/``exec``, no ``np.load(allow_pickle=True)``, no unsafe
  ``yaml.load``.
* A checkpoint holding a pickled object whose ``__reduce__`` would run code is refused with a one-line error
  (and the code does not run) by :func:`codesign.io.load_checkpoint`, by ``pipeline.load_base`` and via the CLI.
* Paths written in a scene file that escape the scene's folder are refused by :func:`codesign.config.resolve_path`;
  the same paths given on the command line are the user's own and are accepted.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch

from codesign import cli
from codesign.config import resolve_path
from codesign.errors import InputError
from codesign.io import load_checkpoint, save_checkpoint
from tests import data_factories as F

PACKAGE = F.REPO / "codesign"
SOURCES = sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def _dotted(node: ast.AST) -> str:
    """``a.b.c`` for a Name/Attribute chain (else '')."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
        return ".".join(reversed(parts))
    return ""


def _kw(call: ast.Call, name: str):
    for k in call.keywords:
        if k.arg == name:
            return k.value
    return None


def _is_true(node) -> bool:
    return isinstance(node, ast.Constant) and node.value is True


def _violations(path: Path, root: Path = F.REPO) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    rel = path.relative_to(root)
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import | ast.ImportFrom):
            names = [a.name for a in node.names] + ([node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
            for n in names:
                if n.split(".")[0] in ("marshal", "shelve", "dill", "cloudpickle"):
                    bad.append(f"{rel}:{node.lineno}: imports {n}")
        if not isinstance(node, ast.Call):
            continue
        name = _dotted(node.func)
        where = f"{rel}:{node.lineno}: {name}("
        if name in ("torch.load",) or name.endswith(".torch.load"):
            if not _is_true(_kw(node, "weights_only")):
                bad.append(f"{where} without weights_only=True")
        elif name in ("pickle.load", "pickle.loads", "pickle.Unpickler", "cPickle.load", "cPickle.loads"):
            bad.append(f"{where} unpickles data")
        elif name in ("eval", "exec", "builtins.eval", "builtins.exec", "compile"):
            bad.append(f"{where} evaluates code")
        elif name in ("np.load", "numpy.load"):
            if _is_true(_kw(node, "allow_pickle")):
                bad.append(f"{where} with allow_pickle=True")
        elif name == "yaml.load":
            loader = _kw(node, "Loader")
            if loader is None or "Safe" not in _dotted(loader):
                bad.append(f"{where} without a SafeLoader")
    return bad


def test_source_scan_finds_the_package():
    assert len(SOURCES) > 20 and PACKAGE / "io.py" in SOURCES


def test_scanner_catches_unsafe_calls(tmp_path):
    """The scan itself works: each unsafe pattern in a sample file is reported, the safe ones are not."""
    sample = tmp_path / "codesign_sample.py"
    sample.write_text(
        "import pickle, torch, numpy as np, marshal\n"
        "torch.load('a')\n"
        "torch.load('a', weights_only=False)\n"
        "torch.load('a', weights_only=True)\n"
        "pickle.loads(b'')\n"
        "eval('1')\n"
        "exec('x = 1')\n"
        "np.load('a', allow_pickle=True)\n"
        "np.load('a', allow_pickle=False)\n"
    )
    found = _violations(sample, root=tmp_path)
    lines = sorted(int(v.split(":")[1]) for v in found)
    assert lines == [1, 2, 3, 5, 6, 7, 8], found


def test_package_never_unpickles_or_evaluates_user_data():
    bad = [v for p in SOURCES for v in _violations(p)]
    assert not bad, "unsafe loading in the package:\n" + "\n".join(bad)


# ------------------------------------------------------------------------------------------ checkpoints

MARKER_NAME = "pwned.txt"


class _Payload:
    """Unpickling this calls ``open(marker, 'w')``: the file's existence proves code ran."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _evil_checkpoint(tmp_path: Path) -> tuple[Path, Path]:
    marker = tmp_path / MARKER_NAME
    path = tmp_path / "evil.pt"
    torch.save({"kind": "fast", "field": {"w": torch.zeros(2)}, "aabb": torch.zeros(2, 3), "x": _Payload(marker)}, path)
    assert not marker.exists()
    return path, marker


def test_load_checkpoint_refuses_a_reduce_payload(tmp_path):
    path, marker = _evil_checkpoint(tmp_path)
    with pytest.raises(ValueError) as info:
        load_checkpoint(path)
    msg = str(info.value)
    assert "evil.pt" in msg and "weights_only" in msg and "\n" not in msg
    assert "weights_only` set to `False`" not in msg, "the error must not advise loading the file unsafely"
    assert not marker.exists(), "unpickling ran the payload"


def test_load_base_refuses_a_reduce_payload(tmp_path):
    from codesign.pipeline import load_base

    path, marker = _evil_checkpoint(tmp_path)
    with pytest.raises(ValueError, match="evil.pt"):
        load_base(path)
    assert not marker.exists()


def test_cli_refuses_a_malicious_base_checkpoint(tmp_path, capsys):
    path, marker = _evil_checkpoint(tmp_path)
    scene = F.write_scene(tmp_path / "scene")
    rc = cli.main(["optimize", str(scene), "--out", str(tmp_path / "out"), "--base", str(path), "-q"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("codesign: error: ") and "evil.pt" in err and len(err.splitlines()) == 1
    assert not marker.exists()


def test_torch_card_refuses_a_malicious_state_dict(tmp_path):
    from codesign.adapters.registry import load_estimator

    path, marker = _evil_checkpoint(tmp_path)
    card = tmp_path / "card.toml"
    card.write_text('[estimator]\nkind = "torch"\nfactory = "codesign.adapters.zoo_nets:tinyseg"\npath = "evil.pt"\n'
                    'task = "segmentation"\n[input]\nsize = [32, 32]\n')
    with pytest.raises(ValueError, match="evil.pt"):
        load_estimator(card)
    assert not marker.exists()


def test_plain_checkpoints_still_load(tmp_path):
    """The refusal is about objects, not about checkpoints: tensors, numbers, strings, nested dicts load."""
    state = {"step": 7, "name": "x", "w": torch.arange(3.0), "nested": {"a": [1, 2.5, "b"], "t": torch.ones(2, 2)}}
    p = save_checkpoint(tmp_path / "ok.pt", state)
    back = load_checkpoint(p)
    assert back["step"] == 7 and back["name"] == "x" and back["nested"]["a"] == [1, 2.5, "b"]
    assert torch.equal(back["w"], state["w"]) and torch.equal(back["nested"]["t"], state["nested"]["t"])


@pytest.mark.parametrize("content", [b"", b"garbage bytes, not a zip", b"PK\x03\x04truncated"], ids=["empty", "garbage", "truncated-zip"])
def test_load_checkpoint_refuses_non_checkpoints_on_one_line(tmp_path, content):
    p = tmp_path / "bad.pt"
    p.write_bytes(content)
    with pytest.raises(ValueError) as info:
        load_checkpoint(p)
    assert "bad.pt" in str(info.value) and "\n" not in str(info.value)


# ----------------------------------------------------------------------------------- scene-file paths


@pytest.mark.parametrize("spec", ["../outside.obj", "sub/../../outside.obj", "/etc/hostname"])
def test_scene_paths_escaping_the_scene_folder_are_refused(tmp_path, spec):
    scene_dir = tmp_path / "scene"
    (scene_dir / "sub").mkdir(parents=True)
    (tmp_path / "outside.obj").write_text("v 0 0 0\n")
    with pytest.raises(InputError, match="escapes the scene folder"):
        resolve_path(spec, scene_dir, what="mesh")


def test_scene_paths_through_a_symlink_out_of_the_folder_are_refused(tmp_path):
    scene_dir = tmp_path / "scene"
    scene_dir.mkdir()
    (tmp_path / "secret.txt").write_text("x")
    (scene_dir / "link.txt").symlink_to(tmp_path / "secret.txt")
    with pytest.raises(InputError, match="escapes the scene folder"):
        resolve_path("link.txt", scene_dir, what="frames folder")


def test_scene_paths_inside_the_folder_and_cli_paths_are_accepted(tmp_path):
    scene_dir = tmp_path / "scene"
    (scene_dir / "sub").mkdir(parents=True)
    (scene_dir / "sub" / "mesh.obj").write_text("v 0 0 0\n")
    (tmp_path / "outside.obj").write_text("v 0 0 0\n")
    assert resolve_path("sub/mesh.obj", scene_dir, what="mesh") == (scene_dir / "sub" / "mesh.obj").resolve()
    assert resolve_path("./sub/../sub/mesh.obj", scene_dir, what="mesh") == (scene_dir / "sub" / "mesh.obj").resolve()
    outside = str(tmp_path / "outside.obj")
    assert resolve_path(outside, scene_dir, what="mesh", from_cli=True) == Path(outside).resolve()


def test_scene_file_cannot_point_its_estimator_outside_its_folder(tmp_path, capsys):
    F.write_onnx(tmp_path / "est" / "model.onnx", F.onnx_identity_model([1, 3, 32, 32]))
    F.write_card(tmp_path / "est")
    scene = F.write_scene(tmp_path / "scene", estimator={"card": "../est/card.toml"})
    rc = cli.main(["optimize", str(scene), "--out", str(tmp_path / "out"), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "estimator card path '../est/card.toml' escapes the scene folder" in err
    assert not (tmp_path / "out").exists()
