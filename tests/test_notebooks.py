"""The notebooks in ``notebooks/`` run top to bottom without a cell error, at their small size.

Each notebook reads ``CODESIGN_NB_SMALL=1`` and picks tiny sizes. The kernel is the ``python3`` kernelspec
run by this interpreter (jupyter_client starts ``python -m ipykernel_launcher`` with ``sys.executable``), so it
sees the same venv. ``OMP_NUM_THREADS=1``: with tiny tensors on a shared, loaded machine, torch's thread pool
costs far more than it gives.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat", reason="nbformat is not installed (pip install -e '.[dev]')")
nbclient = pytest.importorskip("nbclient", reason="nbclient is not installed (pip install -e '.[dev]')")
pytest.importorskip("ipykernel", reason="ipykernel is not installed (pip install -e '.[dev]')")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
NAMES = ["01_quickstart", "02_bring_your_own_onnx", "03_mitsuba_crosscheck", "04_pose_refinement"]
TIMEOUT_S = 120


def test_every_notebook_is_listed_and_stored_without_outputs():
    assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == sorted(NAMES)
    for name in NAMES:
        path = NOTEBOOKS / f"{name}.ipynb"
        assert path.stat().st_size < 100_000, f"{path} is too large for the repo"
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code and 'os.environ.get("CODESIGN_NB_SMALL", "0") == "1"' in code[0].source, (
            f"{name}: the first code cell must read the SMALL flag")
        assert all(not c.outputs and c.execution_count is None for c in code), f"{name}: stored outputs; clear them"


def test_notebooks_build_the_scene_through_the_cli_config_path():
    """The notebooks make views and frames as ``codesign optimize`` does (scene file -> codesign.pipeline), not with
    their own calls and settings: a notebook that rendered its own views without the scene's supersampling got
    other numbers than the CLI."""
    own = ("render_views(", "make_frames(", "resolve_path(")
    for name in NAMES:
        code = "\n".join(c.source for c in nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4).cells
                         if c.cell_type == "code")
        assert not [o for o in own if o in code], f"{name}: builds its own scene ({[o for o in own if o in code]})"
    quick = "\n".join(c.source for c in nbformat.read(NOTEBOOKS / "01_quickstart.ipynb", as_version=4).cells
                       if c.cell_type == "code")
    for step in ("load_scene(codesign.DEFAULT_SCENE", "build_frames(scene)", "views_matching_frames(scene",
                 "scene_views(scene)", "train_base(scene", "load_scene_estimator(scene)"):
        assert step in quick, f"01_quickstart does not call {step}...)"


@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs(name, tmp_path, monkeypatch):
    from jupyter_client.kernelspec import NoSuchKernel, KernelSpecManager

    try:
        KernelSpecManager().get_kernel_spec("python3")
    except NoSuchKernel:
        pytest.skip("no 'python3' Jupyter kernel (install ipykernel into this environment)")
    monkeypatch.setenv("CODESIGN_NB_SMALL", "1")
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    client = nbclient.NotebookClient(nb, timeout=TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    t0 = time.perf_counter()
    client.execute()  # raises CellExecutionError naming the cell and the traceback
    seconds = time.perf_counter() - t0
    print(f"{name}: {seconds:.1f} s ({sys.executable})")
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, f"{name}: {errors[0]['ename']}: {errors[0]['evalue']}"
    ran = [c.execution_count for c in nb.cells if c.cell_type == "code"]
    assert all(n is not None for n in ran), f"{name}: not every code cell ran"
