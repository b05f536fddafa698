"""Schedules of joint pose + field training, as callbacks with ``on_step(snapshot)``.

* :class:`CoarseToFine` — BARF's coarse-to-fine window on the positional encodings (seed 000 eqs. 2-3):
  ``rho`` rises linearly from 0 to ``L`` between ``start`` (10 %) and ``end`` (50 %) of training, then all
  bands stay open. Early on the field sees only low frequencies, so the photometric loss is smooth in the
  poses and the pose gradients point the right way; the high frequencies come in once the poses are close.
* :class:`PoseLRSchedule` — exponential decay of the pose learning rate (BARF: 1e-3 -> 1e-5 over training).

Both read ``snapshot.progress`` (fraction of the run done, in [0, 1]) of
:class:`codesign.optim.callbacks.StepSnapshot`; a callback runs after step ``k`` and sets the value used by
step ``k + 1``, so both also set their step-0 value when constructed.

Example:
    >>> from codesign.fields.encoding import PositionalEncoding
    >>> pe = PositionalEncoding(n_freqs=10)
    >>> c2f = CoarseToFine([pe], L=10)
    >>> float(pe.rho), c2f_rho(0.3, 10), c2f_rho(0.9, 10)
    (0.0, 5.0, 10.0)
"""

from __future__ import annotations

import math
from typing import Iterable

from torch import nn

from codesign.fields.encoding import PositionalEncoding

__all__ = ["c2f_rho", "find_encodings", "CoarseToFine", "PoseLRSchedule", "exponential_lr"]


def c2f_rho(progress: float, L: float, start: float = 0.1, end: float = 0.5) -> float:
    """``rho`` at a training progress in [0, 1]: 0 before ``start``, ``L`` after ``end``, linear between."""
    if not 0.0 <= start < end <= 1.0:
        raise ValueError(f"c2f_rho: need 0 <= start < end <= 1, got start={start}, end={end}")
    frac = (float(progress) - start) / (end - start)
    return float(L) * min(max(frac, 0.0), 1.0)


def find_encodings(module: nn.Module) -> list[PositionalEncoding]:
    """Every positional encoding (PE or IPE) inside a field, in module order."""
    return [m for m in module.modules() if isinstance(m, PositionalEncoding)]


class CoarseToFine:
    """Callback: anneal BARF's coarse-to-fine window of positional encodings.

    Args:
        encodings: encodings with ``set_progress(rho)`` and ``n_freqs`` (e.g. ``find_encodings(field)``),
            or a field module (its encodings are found).
        L: the ``rho`` reached at ``end``; ``None`` uses each encoding's own band count (10 for positions,
            4 for directions in NeRF), as BARF does when it windows both.
        start, end: fractions of training where the ramp starts and ends (seed 000: 0.1 and 0.5).

    Attributes:
        fraction: current ``rho / L`` in [0, 1].
    """

    def __init__(
        self, encodings: Iterable | nn.Module, L: float | None = None, start: float = 0.1, end: float = 0.5
    ) -> None:
        encs = find_encodings(encodings) if isinstance(encodings, nn.Module) else list(encodings)
        if not encs:
            raise ValueError("CoarseToFine: no positional encoding given (the field has none to window)")
        for e in encs:
            if not hasattr(e, "set_progress") or not hasattr(e, "n_freqs"):
                raise ValueError(f"CoarseToFine: {type(e).__name__} has no set_progress(rho) / n_freqs")
        c2f_rho(0.0, 1.0, start, end)  # validates start/end
        self.encodings = encs
        self.L = L
        self.start, self.end = float(start), float(end)
        self.fraction = 0.0
        self._apply(0.0)

    def _apply(self, progress: float) -> None:
        for e in self.encodings:
            top = e.n_freqs if self.L is None else self.L
            e.set_progress(c2f_rho(progress, top, self.start, self.end))
        self.fraction = c2f_rho(progress, 1.0, self.start, self.end)

    def on_step(self, snapshot) -> None:
        self._apply(float(snapshot.progress))

    def on_end(self, snapshot) -> None:
        """Leave every band open after training (the field is then evaluated at full frequency)."""
        self._apply(1.0)


def exponential_lr(progress: float, lr_start: float, lr_end: float) -> float:
    """``lr_start * (lr_end / lr_start) ** progress``: log-linear from ``lr_start`` (0) to ``lr_end`` (1)."""
    if lr_start <= 0 or lr_end <= 0:
        raise ValueError(f"exponential_lr: learning rates must be > 0, got {lr_start}, {lr_end}")
    p = min(max(float(progress), 0.0), 1.0)
    return lr_start * math.exp(p * math.log(lr_end / lr_start))


class PoseLRSchedule:
    """Callback: exponential decay of the pose parameter group's learning rate (BARF's ExponentialLR).

    BARF uses 1e-3 -> 1e-5 over 200k iterations on Blender scenes (units of ~4 m camera distance); our
    object-scale scenes (cameras ~0.3 m away) and runs of a few thousand steps use the defaults
    3e-3 -> 1e-4: twists are in metres and radians, and Adam's step is about ``lr`` per component, so the
    start rate moves a camera by ~1 mm / 0.2 deg per step.

    For loops that hand the group dict straight to a torch optimiser (torch keeps that very dict, so setting
    its ``"lr"`` changes the optimiser). :func:`codesign.optim.train.train_field` copies its
    ``extra_param_groups`` and sets every group's rate to ``base * lr_decay ** progress`` before each step,
    so there the pose rate follows the field's decay (give the pose group its start rate, and ``lr_decay``
    to train_field) and this callback has no effect.

    Args:
        group: the parameter-group dict given to the optimiser (``PoseRefiner.param_group(lr)``).
        lr_start, lr_end: rates at progress 0 and 1.
    """

    def __init__(self, group: dict, lr_start: float = 3e-3, lr_end: float = 1e-4) -> None:
        if not isinstance(group, dict) or "params" not in group:
            raise ValueError("PoseLRSchedule: group must be the parameter-group dict given to the optimiser")
        exponential_lr(0.0, lr_start, lr_end)
        self.group = group
        self.lr_start, self.lr_end = float(lr_start), float(lr_end)
        group["lr"] = self.lr_start

    def on_step(self, snapshot) -> None:
        self.group["lr"] = exponential_lr(float(snapshot.progress), self.lr_start, self.lr_end)
