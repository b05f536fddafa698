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


@pytest.fixture(scope="module")
def executed(tmp_path_factory) -> dict:
    """Every notebook executed top to bottom, each by its own kernel in its own folder, two kernels at a time (the
    kernels are processes of their own: on two cores the second runs beside the first instead of after it).
    name -> (the executed notebook, seconds, the exception execution raised or None)."""
    import asyncio

    from jupyter_client.kernelspec import NoSuchKernel, KernelSpecManager

    try:
        KernelSpecManager().get_kernel_spec("python3")
    except NoSuchKernel:
        pytest.skip("no 'python3' Jupyter kernel (install ipykernel into this environment)")

    async def run(name: str, slots: asyncio.Semaphore):
        async with slots:
            nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
            client = nbclient.NotebookClient(nb, timeout=TIMEOUT_S, kernel_name="python3",
                                             resources={"metadata": {"path": str(tmp_path_factory.mktemp(name))}})
            t0 = time.perf_counter()
            try:
                await client.async_execute()  # raises CellExecutionError naming the cell and the traceback
            except Exception as exc:  # noqa: BLE001 - re-raised by the notebook's own test
                return name, (nb, time.perf_counter() - t0, exc)
            return name, (nb, time.perf_counter() - t0, None)

    async def run_all():
        slots = asyncio.Semaphore(2)
        return dict(await asyncio.gather(*(run(name, slots) for name in NAMES)))

    with pytest.MonkeyPatch.context() as mp:  # the kernels inherit this environment
        mp.setenv("CODESIGN_NB_SMALL", "1")
        mp.setenv("PYOPENGL_PLATFORM", "egl")
        mp.setenv("OMP_NUM_THREADS", "1")
        return asyncio.run(run_all())


@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs(name, executed):
    nb, seconds, exc = executed[name]
    print(f"{name}: {seconds:.1f} s ({sys.executable})")
    if exc is not None:
        raise exc
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, f"{name}: {errors[0]['ename']}: {errors[0]['evalue']}"
    ran = [c.execution_count for c in nb.cells if c.cell_type == "code"]
    assert all(n is not None for n in ran), f"{name}: not every code cell ran"
