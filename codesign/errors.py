"""Errors a user can fix. The CLI turns these (and ValueError/FileNotFoundError from loaders) into exit code 2."""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad input: a scene file, dataset, mesh, estimator card or run folder the user must fix."""
