"""Schedules of joint pose + field training, as callbacks with ``on_step(snapshot)``.

* :class:`CoarseToFine` — BARF's coarse-to-fine window on the positional encodings (seed 000 eqs. 2-3):
  ``rho`` rises linearly from 0 to ``L`` between ``start`` (10 %) and ``end`` (50 %) of training, then all
  bands stay open. Early on the field sees only low frequencies, so the photometric loss is smooth in the
  poses and the pose gradients point the right way; the high frequencies come in once the poses are close.
* :class:`GridCoarseToFine` — the same window for a multi-resolution grid encoding
  (:class:`codesign.fields.grid.GridEncoding`): level ``l >= 1`` of ``L`` is weighted by ``w_{l-1}(rho)``
  (eq. 3 with ``L - 1`` bands), the coarsest level always on, ``rho`` rising from 0 to ``L - 1``.
* :class:`PoseWarmup` — keep a :class:`codesign.pose.refine.PoseRefiner` frozen for the first part of
  training: a freshly initialised field gives pose gradients of arbitrary direction, and Adam turns even tiny
  gradients into full ``lr``-sized steps, so poses refined from step 0 drift before the field shows anything.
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

import torch
from torch import nn

from codesign.fields.encoding import PositionalEncoding, c2f_weights
from codesign.fields.grid import GridEncoding

__all__ = [
    "c2f_rho",
    "find_encodings",
    "CoarseToFine",
    "GridCoarseToFine",
    "grid_level_weights",
    "PoseWarmup",
    "PoseLRSchedule",
    "exponential_lr",
]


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


def grid_level_weights(rho: float, n_levels: int) -> torch.Tensor:
    """(n_levels,) weights of a grid's levels at ``rho`` in ``[0, n_levels - 1]``: 1 for level 0, then
    ``c2f_weights(rho, n_levels - 1)`` (seed 000 eq. 3) for the finer levels."""
    if n_levels < 1:
        raise ValueError(f"grid_level_weights: n_levels must be >= 1, got {n_levels}")
    return torch.cat([torch.ones(1, dtype=torch.float64), c2f_weights(rho, n_levels - 1)])


class GridCoarseToFine:
    """Callback: BARF's coarse-to-fine window on the levels of multi-resolution grid encodings.

    A forward hook on each :class:`~codesign.fields.grid.GridEncoding` multiplies level ``l``'s features by
    :func:`grid_level_weights` (so the finer levels get neither output nor gradient while closed). ``rho``
    rises linearly from 0 to ``L - 1`` between ``start`` and ``end``; :meth:`on_end` removes the hooks, so
    the trained field is afterwards exactly the unwindowed one.

    Args:
        field: a module containing grid encodings (e.g. a ``GridField``).
        start, end: fractions of training where the ramp starts and ends (seed 000: 0.1 and 0.5).
        lo, hi: the window's ``rho / (L - 1)`` before ``start`` and after ``end`` (default 0 and 1: BARF's
            full ramp); a stage of a staged schedule (:mod:`codesign.pose.joint`) opens only part of it.

    Attributes:
        fraction: current ``rho / (L - 1)`` in [0, 1].
    """

    def __init__(self, field: nn.Module, start: float = 0.1, end: float = 0.5, lo: float = 0.0, hi: float = 1.0) -> None:
        encs = [m for m in field.modules() if isinstance(m, GridEncoding)]
        if not encs:
            raise ValueError(f"GridCoarseToFine: {type(field).__name__} has no GridEncoding to window")
        c2f_rho(0.0, 1.0, start, end)  # validates start/end
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"GridCoarseToFine: need 0 <= lo <= hi <= 1, got lo={lo}, hi={hi}")
        self.start, self.end = float(start), float(end)
        self.lo, self.hi = float(lo), float(hi)
        self.fraction = 0.0
        self._weights: dict[int, torch.Tensor] = {}
        self._handles = []
        for e in encs:
            self._handles.append(e.register_forward_hook(self._hook))
        self.encodings = encs
        self._apply(0.0)

    def _hook(self, module, inputs, output):
        w = self._weights[id(module)].to(dtype=output.dtype, device=output.device)
        return output * w.repeat_interleave(module.n_features)

    def _apply(self, progress: float) -> None:
        self.fraction = self.lo + (self.hi - self.lo) * c2f_rho(progress, 1.0, self.start, self.end)
        for e in self.encodings:  # an encoding may hold some of a layout's levels (a field's colour-only ones)
            w = grid_level_weights(self.fraction * (e.total_levels - 1), e.total_levels)
            self._weights[id(e)] = w[e.first_level : e.first_level + e.n_levels]

    def on_step(self, snapshot) -> None:
        self._apply(float(snapshot.progress))

    def on_end(self, snapshot) -> None:
        """Open every level and remove the hooks."""
        self._apply(1.0)
        for h in self._handles:
            h.remove()
        self._handles = []


class PoseWarmup:
    """Callback: keep a pose refiner frozen (applied, no gradient) until ``until`` of training, then free it.

    Args:
        refiner: a :class:`codesign.pose.refine.PoseRefiner` (anything with a ``frozen`` attribute).
        until: fraction of training in [0, 1) during which the poses stay fixed.
    """

    def __init__(self, refiner, until: float = 0.2) -> None:
        if not hasattr(refiner, "frozen"):
            raise ValueError(f"PoseWarmup: {type(refiner).__name__} has no 'frozen' attribute (use a PoseRefiner)")
        if not 0.0 <= until < 1.0:
            raise ValueError(f"PoseWarmup: until must be in [0, 1), got {until}")
        self.refiner, self.until = refiner, float(until)
        refiner.frozen = self.until > 0.0

    def on_step(self, snapshot) -> None:
        # Runs after step k: sets whether step k + 1 may move the poses.
        self.refiner.frozen = float(snapshot.progress) < self.until

    def on_end(self, snapshot) -> None:
        self.refiner.frozen = False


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
