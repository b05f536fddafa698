"""codesign: the smallest change to an object's appearance that makes a frozen perception model succeed.

The public API (used by the CLI and the notebooks) is re-exported here lazily, so ``import codesign`` stays
cheap and optional heavy parts (pyrender, Mitsuba) load only when used::

    import codesign
    scene = codesign.load_scene(codesign.DEFAULT_SCENE)
    base, metrics = codesign.train_base(scene, None)
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "load_config": "codesign.config",
    "DEFAULT_SCENE": "codesign.config",
    "Config": "codesign.config",
    "load_scene": "codesign.pipeline",
    "train_base": "codesign.pipeline",
    "load_base": "codesign.pipeline",
    "build_frames": "codesign.pipeline",
    "load_scene_estimator": "codesign.pipeline",
    "optimise_perturbation": "codesign.pipeline",
    "heldout_scores": "codesign.pipeline",
    "change_size": "codesign.pipeline",
    "run_optimize": "codesign.pipeline",
    "run_train": "codesign.pipeline",
    "load_estimator": "codesign.adapters.registry",
    "write_report": "codesign.report",
    "InputError": "codesign.errors",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'codesign' has no attribute {name!r}")
