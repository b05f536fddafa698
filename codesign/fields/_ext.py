"""Loader of the fields' C++ extension (``csrc/grid.cpp``): compiled on first use, cached, never fatal.

``torch.utils.cpp_extension.load`` builds the sources with ninja into torch's default extension cache
(``$TORCH_EXTENSIONS_DIR`` or ``~/.cache/torch_extensions``) and reuses the build while the sources are
unchanged; the first build takes tens of seconds. If the compiler or ninja is missing or the build fails,
:func:`load_grid_ext` warns once and returns ``None``, and the grid falls back to its pure-PyTorch path.
"""

from __future__ import annotations

import logging
import threading
import warnings
from pathlib import Path
from types import ModuleType

__all__ = ["load_grid_ext", "grid_ext_error"]

_CSRC = Path(__file__).resolve().parent / "csrc"
_lock = threading.Lock()
_state: dict[str, object] = {}


def load_grid_ext() -> ModuleType | None:
    """The compiled grid module (``forward``, ``backward``), or ``None`` when it cannot be built."""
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
        try:
            from torch.utils.cpp_extension import load

            module = load(
                name="codesign_fields_grid",
                sources=[str(_CSRC / "grid.cpp")],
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
        _state["module"] = module
        return module


def grid_ext_error() -> str | None:
    """Why the extension failed to build (``None`` if it built or was not tried)."""
    return _state.get("error")  # type: ignore[return-value]
