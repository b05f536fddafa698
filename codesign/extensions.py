"""Loader of the package's C++ extensions: compiled once per machine, cached, never fatal.

Three kernels: ``fields/csrc/grid.cpp`` (the grid lookup and its backward), ``fields/csrc/mlp.cpp`` (the tiny
MLPs' fused forward and backward, built with ``-march=native``, so its build is also keyed by the CPU) and
``render/csrc/render.cpp`` (the renderer's bins, occupancy test and packed compositing with its backward).
``torch.utils.cpp_extension.load`` builds the sources with ninja into torch's extension cache
(``$TORCH_EXTENSIONS_DIR`` or ``~/.cache/torch_extensions``) and reuses the build while the sources are
unchanged; the first build takes about a minute on a 2-core CPU. A module's name carries a hash of its
source, so every checkout with the same source shares one build (built from a copy of the source in the
build directory, so that no checkout's path makes ninja rebuild it). ``make`` (the venv step of ``make demo``
/ ``make test``) builds them at install time (``python -m codesign.extensions``); otherwise training builds
them before its timer starts, saying so (:func:`load_grid_ext` with ``announce``). If the compiler or ninja is
missing or a build fails, the loader warns once and returns ``None``, and the field or renderer falls back to
its pure-PyTorch path.

``python -m codesign.extensions`` also imports pymatting once where it is installed (the ``sfm`` extra's
closed-form matting, :mod:`codesign.data.automask`): numba compiles its kernels on that first import (~45 s on a
2-core CPU) and caches them, so the compile happens at install and not in a user's first ``--auto-masks`` run.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Callable

__all__ = ["load_grid_ext", "grid_ext_error", "grid_ext_built", "load_mlp_ext", "mlp_ext_error", "load_render_ext",
           "render_ext_error", "EXT_NAME", "MLP_EXT_NAME"]

_CSRC = Path(__file__).resolve().parent / "fields" / "csrc"
_RENDER_CSRC = Path(__file__).resolve().parent / "render" / "csrc"
_lock = threading.Lock()


def _cpu_signature() -> bytes:
    """The CPU's model and feature flags (/proc/cpuinfo): a ``-march=native`` build is only good for them."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return b"unknown"
    keep = [ln for ln in lines if ln.startswith(("model name", "flags"))][:2]
    return "\n".join(keep).encode()


@dataclass(frozen=True)
class _Kernel:
    source: str
    what: str
    cflags: tuple[str, ...]
    per_cpu: bool = False
    csrc: Path = _CSRC
    package: str = "fields"

    @property
    def name(self) -> str:
        data = (self.csrc / self.source).read_bytes() + (_cpu_signature() if self.per_cpu else b"")
        return f"codesign_{self.package}_{Path(self.source).stem}_" + hashlib.sha1(data).hexdigest()[:12]


_GRID = _Kernel("grid.cpp", "C++ grid kernel", ("-O3", "-fopenmp"))
_MLP = _Kernel("mlp.cpp", "C++ MLP kernel", ("-O3", "-march=native", "-ffp-contract=fast", "-fopenmp"), per_cpu=True)
# No -march and no FMA contraction: sample positions round as torch's element-wise operations do.
_RENDER = _Kernel("render.cpp", "C++ render kernel", ("-O3", "-ffp-contract=off", "-fopenmp"), csrc=_RENDER_CSRC,
                  package="render")
_state: dict[str, dict[str, object]] = {}
EXT_NAME = _GRID.name
"""The grid extension's name: its source's hash, so identical sources in two checkouts share one cached build."""
MLP_EXT_NAME = _MLP.name
"""The MLP extension's name: its source's and this CPU's hash."""


def _stable_source(kernel: _Kernel = _GRID) -> Path:
    """The kernel's source copied into its build directory, whose path depends only on the source's hash: torch
    writes the source's path into the build's ninja file, so building from each checkout's own copy rebuilt the
    kernel (~30 s) whenever another checkout (a clone, a worktree) had loaded it last. The package's own file
    when the build directory cannot be had."""
    own = kernel.csrc / kernel.source
    try:
        from torch.utils.cpp_extension import _get_build_directory

        from codesign.io import atomic_write_bytes

        target = Path(_get_build_directory(kernel.name, verbose=False)) / kernel.source
        data = own.read_bytes()
        if not target.is_file() or target.read_bytes() != data:
            atomic_write_bytes(target, data)
        return target
    except Exception:  # noqa: BLE001 - a private torch helper, a read-only cache: build from the package
        return own


def _built(kernel: _Kernel) -> bool:
    try:
        from torch.utils.cpp_extension import _get_build_directory

        return (Path(_get_build_directory(kernel.name, verbose=False)) / f"{kernel.name}.so").is_file()
    except Exception:  # noqa: BLE001 - a private torch helper: when in doubt, say it is not built
        return False


def grid_ext_built() -> bool:
    """Whether torch's extension cache already holds a build of the grid kernel (loading it is then quick)."""
    return _built(_GRID)


def _load(kernel: _Kernel, announce: Callable[[str], None] | None) -> ModuleType | None:
    state = _state.setdefault(kernel.source, {})
    if "module" in state:
        return state["module"]  # type: ignore[return-value]
    with _lock:
        if "module" in state:
            return state["module"]  # type: ignore[return-value]
        module: ModuleType | None
        # torch logs "No CUDA runtime is found" on CPU-only machines when cpp_extension is imported; it is
        # noise for a CPU build and would break the CLI's one-line error contract, so it is silenced here.
        ext_log = logging.getLogger("torch.utils.cpp_extension")
        old_level = ext_log.level
        ext_log.setLevel(logging.ERROR)
        building = announce is not None and not _built(kernel)
        if building:
            announce(f"compiling the {kernel.what} (once per machine; about a minute on 2 cores)")
        t0 = time.perf_counter()
        try:
            from torch.utils.cpp_extension import load

            module = load(name=kernel.name, sources=[str(_stable_source(kernel))], extra_cflags=list(kernel.cflags),
                          extra_ldflags=["-fopenmp"], verbose=False)
        except Exception as exc:  # noqa: BLE001 - any build failure means: use the pure path
            state["error"] = f"{type(exc).__name__}: {exc}"
            warnings.warn(
                f"codesign.{kernel.package}: the {kernel.what} could not be compiled "
                f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__}); "
                "using the slower pure-PyTorch path. Install a C++ compiler and ninja to enable it.",
                RuntimeWarning,
                stacklevel=3,
            )
            module = None
        finally:
            ext_log.setLevel(old_level)
        if building and module is not None:
            announce(f"compiled the {kernel.what} in {time.perf_counter() - t0:.0f} s (cached for later runs)")
        state["module"] = module
        return module


def load_grid_ext(announce: Callable[[str], None] | None = None) -> ModuleType | None:
    """The compiled grid module (``forward``, ``backward``), or ``None`` when it cannot be built.

    ``announce(message)`` is told before a build starts and when it ends (not when the cache holds one).
    """
    return _load(_GRID, announce)


def load_mlp_ext(announce: Callable[[str], None] | None = None) -> ModuleType | None:
    """The compiled MLP module (``mlp_forward``, ``mlp_backward``), or ``None`` when it cannot be built."""
    return _load(_MLP, announce)


def load_render_ext(announce: Callable[[str], None] | None = None) -> ModuleType | None:
    """The compiled render module (``occupied_bins``, ``packed_weights``, ``composite_forward`` / ``_backward``),
    or ``None`` when it cannot be built."""
    return _load(_RENDER, announce)


def grid_ext_error() -> str | None:
    """Why the grid extension failed to build (``None`` if it built or was not tried)."""
    return _state.get(_GRID.source, {}).get("error")  # type: ignore[return-value]


def mlp_ext_error() -> str | None:
    """Why the MLP extension failed to build (``None`` if it built or was not tried)."""
    return _state.get(_MLP.source, {}).get("error")  # type: ignore[return-value]


def render_ext_error() -> str | None:
    """Why the render extension failed to build (``None`` if it built or was not tried)."""
    return _state.get(_RENDER.source, {}).get("error")  # type: ignore[return-value]


if __name__ == "__main__":  # ``python -m codesign.extensions``: build (or find) the kernels now
    import sys

    say = lambda m: print(f"[codesign] {m}", file=sys.stderr, flush=True)  # noqa: E731
    for load_it, err, what in ((load_grid_ext, grid_ext_error, "grid"), (load_mlp_ext, mlp_ext_error, "MLP"),
                               (load_render_ext, render_ext_error, "render")):
        mod = load_it(announce=say)
        say(f"C++ {what} kernel: {'ready' if mod is not None else 'unavailable, pure-PyTorch fallback: ' + str(err())}")
    import importlib.util
    import time

    if importlib.util.find_spec("pymatting") is not None:  # the sfm extra's matting (codesign.data.automask)
        # numba compiles pymatting's kernels on its first import (~45 s here) and caches them beside its sources:
        # done at install, not in a user's first photos2dataset --auto-masks (or in each fresh CI run's tests).
        t0 = time.perf_counter()
        import pymatting  # noqa: F401

        say(f"pymatting's numba kernels: ready ({time.perf_counter() - t0:.0f} s)")
