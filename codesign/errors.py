"""Errors a user can fix: the only exceptions the CLI turns into exit code 2 (one line, no traceback).

Everything else that escapes a command (a ``ValueError`` from a tensor shape deep in torch, say) is a bug of
ours: exit code 1, one line, and ``--debug`` for the traceback. Code that reads a user's file (scene file,
estimator card, ONNX model, mesh, frames, dataset, checkpoint) raises these; both subclass the built-in
exceptions they replace, so callers that catch ``ValueError`` / ``FileNotFoundError`` keep working.
"""

from __future__ import annotations

__all__ = ["InputError", "MissingInputError", "first_line"]


class InputError(ValueError):
    """Bad input: a scene file, dataset, mesh, estimator card or run folder the user must fix."""


class MissingInputError(InputError, FileNotFoundError):
    """A file or folder the user named (or a file that names it) does not exist."""

    def __str__(self) -> str:  # one message, not OSError's "[Errno ...]" form
        return str(self.args[0]) if self.args else ""


def first_line(exc: BaseException) -> str:
    """An exception's message cut to its first line (its type's name when it has none), for one-line errors."""
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]
