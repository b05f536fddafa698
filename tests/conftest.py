"""Shared fixtures: dtype parameters, tolerance table, paths to optional real assets."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
YCB_CAN = SHARED / "assets" / "ycb" / "005_tomato_soup_can"

# The longest test files, longest first (their tests' total --durations on this 2-core machine: ~80, ~55, ~40 and
# ~35 s). They are collected first, so that `make test`'s parallel workers (pytest-xdist, a file per worker)
# start them first and the short files fill in around them; collected last, two of them could end up in a
# row on one worker while the other sat idle.
LONG_FILES = ("test_crash_safety.py", "test_sweep.py", "test_bench.py", "test_notebooks.py")


def pytest_collection_modifyitems(config, items) -> None:
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FILES)))  # stable: the rest keep their order


# One tolerance table per dtype (absolute, relative) for comparisons of computed values.
TOL = {torch.float32: (1e-5, 1e-4), torch.float64: (1e-10, 1e-9)}


@pytest.fixture(params=[torch.float32, torch.float64], ids=["f32", "f64"])
def dtype(request) -> torch.dtype:
    return request.param


@pytest.fixture
def ycb_can() -> Path:
    """Folder of the real YCB soup can; the test skips when ../shared is not beside the checkout."""
    if not (YCB_CAN / "textured.obj").exists():
        pytest.skip(f"real YCB can not found at {YCB_CAN} (../shared absent in this checkout)")
    return YCB_CAN


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture
def one_thread():
    """One intra-op torch thread for the test (the CI machine is shared), restored afterwards."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
