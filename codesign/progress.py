"""Progress bars for long work, all from one library (tqdm), as the co-design loop and field training show them,
and the commands' one-line status messages (:func:`say`).

Bars go to stderr (stdout stays for results), vanish when done (``leave=False``) and are off unless asked for:
library functions take ``progress: bool = False`` and the pipeline passes ``progress=not quiet``, so ``--quiet``
silences every one of them.

Example:
    >>> [x for x in bar(range(3), desc="squares", enabled=False)]
    [0, 1, 2]
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any

__all__ = ["bar", "say"]


def bar(iterable: Iterable | None = None, *, desc: str, total: int | None = None, enabled: bool = True,
        unit: str = "it", **kwargs: Any):
    """A tqdm bar over ``iterable`` (or a manual one: ``total`` and ``.update(n)``), on stderr; ``enabled=False``
    gives the same object doing nothing (so callers need no branch)."""
    from tqdm.auto import tqdm

    return tqdm(iterable, desc=desc, total=total, disable=not enabled, leave=False, file=sys.stderr, unit=unit,
                dynamic_ncols=True, **kwargs)


def say(quiet: bool, msg: str) -> None:
    """A status line on stderr (``[codesign] msg``), unless ``quiet``."""
    if not quiet:
        print(f"[codesign] {msg}", file=sys.stderr, flush=True)
