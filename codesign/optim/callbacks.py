"""Callbacks for the training loops: they get a read-only snapshot of each step, never the trainer.

Logging, history, schedules (e.g. BARF's coarse-to-fine window: ``field.set_progress(s.progress)``) and
periodic evaluation are callbacks; the loop itself only calls ``on_step`` and, if present, ``on_end``.

Example:
    >>> h = HistoryCallback(every=1)
    >>> h.on_step(StepSnapshot(step=0, progress=0.0, loss=1.0, psnr=0.0, elapsed=0.1, lr=1e-2))
    >>> h.records[0]["loss"]
    1.0
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

from codesign.io import atomic_write_text

__all__ = ["StepSnapshot", "Callback", "HistoryCallback", "LoggingCallback", "FunctionCallback", "ProbeCallback",
           "call_end"]


@dataclass(frozen=True)
class StepSnapshot:
    """What a callback sees after optimiser step ``step`` (0-based).

    Attributes:
        step: index of the step just taken.
        progress: fraction of the run done, in [0, 1] (by steps or by time, whichever is further).
        loss: the step's total loss; psnr: PSNR (dB) of the step's ray batch.
        elapsed: training seconds so far (time spent inside callbacks is not counted).
        lr: current learning rate of the field's parameter group.
        extras: read-only named scalars (individual loss terms, occupied fraction, ...).
    """

    step: int
    progress: float
    loss: float
    psnr: float
    elapsed: float
    lr: float
    extras: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))

    def as_dict(self) -> dict[str, Any]:
        return {
            "step": self.step, "progress": self.progress, "loss": self.loss, "psnr": self.psnr,
            "elapsed": self.elapsed, "lr": self.lr, "extras": dict(self.extras),
        }


@runtime_checkable
class Callback(Protocol):
    """Anything with ``on_step(snapshot)``; an optional ``on_end(snapshot)`` is called once after the loop."""

    def on_step(self, snapshot: StepSnapshot) -> None: ...


def call_end(callbacks, snapshot: StepSnapshot | None) -> None:
    """Call ``on_end`` on the callbacks that define it."""
    if snapshot is None:
        return
    for cb in callbacks:
        end = getattr(cb, "on_end", None)
        if end is not None:
            end(snapshot)


class HistoryCallback:
    """Keeps every ``every``-th snapshot (and the last one) as a dict in ``records``."""

    def __init__(self, every: int = 1) -> None:
        if every < 1:
            raise ValueError(f"HistoryCallback: every must be >= 1, got {every}")
        self.every = every
        self.records: list[dict[str, Any]] = []

    def on_step(self, s: StepSnapshot) -> None:
        if s.step % self.every == 0:
            self.records.append(s.as_dict())

    def on_end(self, s: StepSnapshot) -> None:
        if not self.records or self.records[-1]["step"] != s.step:
            self.records.append(s.as_dict())


class LoggingCallback:
    """Writes every ``every``-th snapshot as a JSON line to ``path`` (rewritten atomically) and/or prints it."""

    def __init__(self, every: int = 100, path: str | Path | None = None, printer: Callable[[str], None] | None = None):
        if every < 1:
            raise ValueError(f"LoggingCallback: every must be >= 1, got {every}")
        self.every, self.path, self.printer = every, (Path(path) if path else None), printer
        self._lines: list[str] = []

    def _emit(self, s: StepSnapshot) -> None:
        d = s.as_dict()
        d = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}
        line = json.dumps(d)
        self._lines.append(line)
        if self.path is not None:
            atomic_write_text(self.path, "\n".join(self._lines) + "\n")
        if self.printer is not None:
            self.printer(f"step {s.step} loss {s.loss:.4g} psnr {s.psnr:.2f} lr {s.lr:.2e} t {s.elapsed:.1f}s")

    def on_step(self, s: StepSnapshot) -> None:
        if s.step % self.every == 0:
            self._emit(s)

    def on_end(self, s: StepSnapshot) -> None:
        self._emit(s)


class FunctionCallback:
    """Wraps a plain function ``fn(snapshot)``, called every ``every`` steps."""

    def __init__(self, fn: Callable[[StepSnapshot], None], every: int = 1) -> None:
        self.fn, self.every = fn, every

    def on_step(self, s: StepSnapshot) -> None:
        if s.step % self.every == 0:
            self.fn(s)


class ProbeCallback:
    """Calls ``measure(snapshot) -> dict`` every ``every`` seconds of training time and after the last step.

    ``curve`` keeps ``{"elapsed", "step", **measure(snapshot)}`` per call: a held-out PSNR against training time,
    say (the trainer leaves callback time out of ``elapsed``, so a probe costs no training budget).
    """

    def __init__(self, measure: Callable[[StepSnapshot], Mapping[str, Any]], every: float) -> None:
        if every <= 0:
            raise ValueError(f"ProbeCallback: every must be > 0 seconds, got {every}")
        self.measure, self.every = measure, float(every)
        self.next_t = 0.0
        self.curve: list[dict[str, Any]] = []

    def _record(self, s: StepSnapshot) -> None:
        self.curve.append({"elapsed": s.elapsed, "step": s.step, **self.measure(s)})

    def on_step(self, s: StepSnapshot) -> None:
        if s.elapsed >= self.next_t:
            self._record(s)
            self.next_t = s.elapsed + self.every

    def on_end(self, s: StepSnapshot) -> None:
        if not self.curve or self.curve[-1]["step"] != s.step:
            self._record(s)
