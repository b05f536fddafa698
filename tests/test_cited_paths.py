"""Every ``benchmarks/...`` path that the README, the Markdown files, the notebooks and the docstrings cite is in
git (issue #25 item 11): a figure can only be traced to a result file that is committed, and
``benchmarks/results/`` is ignored by git (benchmark runs write there; what a figure cites goes to
``benchmarks/figures/``)."""

from __future__ import annotations

import ast
import fnmatch
import json
import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CITED = re.compile(r"benchmarks/[A-Za-z0-9_.*<>/-]*")


def _tracked() -> list[str]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        pytest.skip(f"not a git checkout ({e})")
    return out.splitlines()


def _docstrings(source: str) -> list[str]:
    tree = ast.parse(source)
    nodes = [tree] + [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))]
    return [d for d in (ast.get_docstring(n, clean=False) for n in nodes) if d]


def _texts(tracked: list[str]) -> dict[str, str]:
    """Where paths are cited: Markdown files, notebooks' Markdown cells, notebook sources' Markdown strings,
    and the docstrings of every tracked Python file outside tests/."""
    out: dict[str, str] = {}
    for rel in tracked:
        path = REPO / rel
        if not path.is_file():
            continue
        if rel.endswith(".md"):
            out[rel] = path.read_text(encoding="utf-8")
        elif rel.endswith(".ipynb"):
            cells = json.loads(path.read_text(encoding="utf-8"))["cells"]
            out[rel] = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "markdown")
        elif rel.endswith(".py") and not rel.startswith("tests/"):  # tests name such paths to check them
            source = path.read_text(encoding="utf-8")
            parts = _docstrings(source)
            if rel.startswith("notebooks/"):  # notebook builders: their Markdown cells are 'md:' strings
                parts += re.findall(r"'''md:(.*?)'''", source, flags=re.S)
            out[rel] = "\n".join(parts)
    return out


def _exists(cited: str, tracked: list[str]) -> bool:
    pattern = re.sub(r"<[^>]*>", "*", cited)
    if "*" in pattern:
        return any(fnmatch.fnmatch(t, pattern) for t in tracked)
    folder = pattern.rstrip("/") + "/"
    return pattern in tracked or any(t.startswith(folder) for t in tracked)


def test_every_cited_benchmarks_path_is_in_git():
    tracked = _tracked()
    missing = []
    for rel, text in _texts(tracked).items():
        for m in CITED.finditer(text):
            cited = m.group(0).rstrip(".,;:)")
            if not _exists(cited, tracked):
                line = text.count("\n", 0, m.start()) + 1
                missing.append(f"{rel} (text line {line}): {cited}")
    assert not missing, "cited but not in git:\n" + "\n".join(missing)


def test_the_check_finds_an_uncommitted_path():
    tracked = ["benchmarks/figures/a.json", "benchmarks/bench_x.py"]
    assert _exists("benchmarks/figures/a.json", tracked) and _exists("benchmarks/figures/", tracked)
    assert _exists("benchmarks/figures/*.json", tracked) and _exists("benchmarks/bench_<name>.py", tracked)
    assert not _exists("benchmarks/results/pose_joint.json", tracked)
    assert not _exists("benchmarks/results", tracked) and not _exists("benchmarks/results/pose_*.json", tracked)
    text = _texts(["README.md"])["README.md"]
    assert "benchmarks/figures/" in text  # the README is read
