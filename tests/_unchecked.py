"""Run-time shape and type checks off for one block.

The suite checks every annotation of ``codesign`` at run time (jaxtyping's import hook with beartype, see
``pyproject.toml``), so a badly shaped argument fails its annotation before the function's own check can say
what is wrong. Outside the suite nothing checks the annotations: a caller sees the function's own ``ValueError``.
The tests of those messages run their bad call inside :func:`unchecked`.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import jaxtyping


@contextmanager
def unchecked() -> Iterator[None]:
    before = jaxtyping.config.jaxtyping_disable
    jaxtyping.config.update("jaxtyping_disable", True)
    try:
        yield
    finally:
        jaxtyping.config.update("jaxtyping_disable", before)
