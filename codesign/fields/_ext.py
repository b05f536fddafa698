"""Loader of the fields' C++ extension (``csrc/grid.cpp``): compiled once per machine, cached, never fatal.

``torch.utils.cpp_extension.load`` builds the sources with ninja into torch's extension cache
(``$TORCH_EXTENSIONS_DIR`` or ``~/.cache/torch_extensions``) and reuses the build while the sources are
unchanged; the first build takes about a minute on a 2-core CPU. The module's name carries a hash of the
source, so every checkout with the same ``grid.cpp`` shares one build (built from a copy of the source in the
build directory, so that no checkout's path makes ninja rebuild it). ``make`` (the venv step of ``make demo``
/ ``make test``) builds it at install time (``python -m codesign.fields._ext``); otherwise training builds it
before its timer starts, saying so (:func:`load_grid_ext` with ``announce``). If the compiler or ninja is
missing or the build fails, :func:`load_grid_ext` warns once and returns ``None``, and the grid falls back to
its pure-PyTorch path.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
import warnings
from pathlib import Path
from types import ModuleType
from typing import Callable

__all__ = ["load_grid_ext", "grid_ext_error", "grid_ext_built", "EXT_NAME"]

_CSRC = Path(__file__).resolve().parent / "csrc"
_lock = threading.Lock()
_state: dict[str, object] = {}
EXT_NAME = "codesign_fields_grid_" + hashlib.sha1((_CSRC / "grid.cpp").read_bytes()).hexdigest()[:12]
"""The extension's name: its source's hash, so identical sources in two checkouts share one cached build."""


def _stable_source() -> Path:
    """``grid.cpp`` copied into its build directory, whose path depends only on the source's hash: torch writes
    the source's path into the build's ninja file, so building from each checkout's own copy rebuilt the kernel
    (~30 s) whenever another checkout (a clone, a worktree) had loaded it last. The package's own file when the
    build directory cannot be had."""
    own = _CSRC / "grid.cpp"
    try:
        from torch.utils.cpp_extension import _get_build_directory

        from codesign.io import atomic_write_bytes

        target = Path(_get_build_directory(EXT_NAME, verbose=False)) / "grid.cpp"
        data = own.read_bytes()
        if not target.is_file() or target.read_bytes() != data:
            atomic_write_bytes(target, data)
        return target
    except Exception:  # noqa: BLE001 - a private torch helper, a read-only cache: build from the package
        return own


def grid_ext_built() -> bool:
    """Whether torch's extension cache already holds a build of this source (loading it is then quick)."""
    try:
        from torch.utils.cpp_extension import _get_build_directory

        return (Path(_get_build_directory(EXT_NAME, verbose=False)) / f"{EXT_NAME}.so").is_file()
    except Exception:  # noqa: BLE001 - a private torch helper: when in doubt, say it is not built
        return False


def load_grid_ext(announce: Callable[[str], None] | None = None) -> ModuleType | None:
    """The compiled grid module (``forward``, ``backward``), or ``None`` when it cannot be built.

    ``announce(message)`` is told before a build starts and when it ends (not when the cache holds one).
    """
    if "module" in _state:
        return _state["module"]  # type: ignore[return-value]
    with _lock:
        if "module" in _state:
            return _state["module"]  # type: ignore[return-value]
        module: ModuleType | None
        # torch logs "No CUDA runtime is found" on CPU-only machines when cpp_extension is imported; it is
        # noise for a CPU build and would break the CLI's one-line error contract, so it is silenced here.
        ext_log = logging.getLogger("torch.utils.cpp_extension")
        old_level = ext_log.level
        ext_log.setLevel(logging.ERROR)
        building = announce is not None and not grid_ext_built()
        if building:
            announce("compiling the C++ grid kernel (once per machine; about a minute on 2 cores)")
        t0 = time.perf_counter()
        try:
            from torch.utils.cpp_extension import load

            module = load(
                name=EXT_NAME,
                sources=[str(_stable_source())],
                extra_cflags=["-O3", "-fopenmp"],
                extra_ldflags=["-fopenmp"],
                verbose=False,
            )
        except Exception as exc:  # noqa: BLE001 - any build failure means: use the pure path
            _state["error"] = f"{type(exc).__name__}: {exc}"
            warnings.warn(
                "codesign.fields: the C++ grid kernel could not be compiled "
                f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__}); "
                "using the slower pure-PyTorch lookup. Install a C++ compiler and ninja to enable it.",
                RuntimeWarning,
                stacklevel=2,
            )
            module = None
        finally:
            ext_log.setLevel(old_level)
        if building and module is not None:
            announce(f"compiled the C++ grid kernel in {time.perf_counter() - t0:.0f} s (cached for later runs)")
        _state["module"] = module
        return module


def grid_ext_error() -> str | None:
    """Why the extension failed to build (``None`` if it built or was not tried)."""
    return _state.get("error")  # type: ignore[return-value]


if __name__ == "__main__":  # ``python -m codesign.fields._ext``: build (or find) the kernel now
    import sys

    mod = load_grid_ext(announce=lambda m: print(f"[codesign] {m}", file=sys.stderr, flush=True))
    print(f"[codesign] C++ grid kernel: {'ready' if mod is not None else 'unavailable, pure-PyTorch fallback: ' + str(grid_ext_error())}",
          file=sys.stderr)
