"""The co-design loop: Adam on the perturbation's parameters only, scoring in one place.

The loop is composed (STYLE rule 11): an *objective* (sampler → render → estimator → task loss + budget,
see :class:`codesign.optim.problem.CodesignObjective`) returns the scalar loss and named terms for one step;
the loop owns the optimiser, the time/step budget (:class:`LoopSchedule`), the finite-ness guard and the
callbacks, and returns a :class:`CodesignResult`.

Numerics: a step whose loss or gradient is not finite is *skipped* (parameters and Adam state untouched) and
counted; 10 skipped steps in a row raise :class:`FloatingPointError` naming the step and the
term that went bad, so a run never silently ends on a NaN result.

Example:
    >>> w = torch.zeros(3, requires_grad=True)
    >>> res = codesign_loop([w], lambda step, gen: (((w - 1.0) ** 2).sum(), {}), LoopSchedule(200, lr=0.1))
    >>> bool(torch.allclose(w, torch.ones(3), atol=1e-2))
    True
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Callable, Iterable, Literal, Protocol, Sequence, runtime_checkable

import torch
from torch import Tensor

from codesign.optim.callbacks import Callback, StepSnapshot, call_end

__all__ = ["CodesignResult", "LoopSchedule", "StepObjective", "codesign_loop"]


@runtime_checkable
class StepObjective(Protocol):
    def __call__(self, step: int, generator: torch.Generator) -> tuple[Tensor, dict[str, float]]:
        """Scalar loss (with a graph to the parameters) and named float terms for logging."""
        ...


@dataclass
class CodesignResult:
    steps_done: int
    elapsed_s: float
    stopped: Literal["steps", "time"]
    skipped_steps: int
    history: list[dict] = field(default_factory=list)
    optimizer_state: dict | None = None


@dataclass(frozen=True)
class LoopSchedule:
    """How long :func:`codesign_loop` runs, at which learning rate, from which seed."""

    steps: int
    """Total number of steps (a resumed run continues from ``start_step``)."""
    lr: float
    """Adam's learning rate (betas 0.9, 0.99)."""
    max_seconds: float = 0.0
    """Wall-clock budget (0: none)."""
    seed: int = 0
    """Step ``k``'s generator is seeded from ``seed`` and ``k``, so a resumed run draws what an unbroken one does."""


def _finite_grads(params: Sequence[Tensor]) -> bool:
    return all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in params)


def codesign_loop(
    params: Iterable[Tensor],
    objective: StepObjective | Callable[[int, torch.Generator], tuple[Tensor, dict[str, float]]],
    schedule: LoopSchedule,
    *,
    callbacks: Sequence[Callback] = (),
    start_step: int = 0,
    optimizer_state: dict | None = None,
    on_optimizer: Callable[[torch.optim.Optimizer], None] | None = None,
) -> CodesignResult:
    """Minimise ``objective`` over ``params`` with Adam.

    Args:
        params: the perturbation's parameters (the base field and the estimator stay frozen).
        objective: ``(step, generator) -> (loss, terms)``.
        schedule: see :class:`LoopSchedule`; ``start_step``, ``optimizer_state``: where a resumed run continues.
        callbacks: objects with ``on_step(StepSnapshot)`` (:mod:`codesign.optim.callbacks`; the step's terms are
            in ``snapshot.extras``); logging, checkpoints, schedules.
        on_optimizer: called once with the Adam optimiser (so checkpoints can include its state).
    """
    params = [p for p in params if p.requires_grad]
    if not params:
        raise ValueError("codesign_loop: no trainable parameters (is the perturbation frozen?)")
    if not (schedule.lr > 0 and math.isfinite(schedule.lr)):
        raise ValueError(f"codesign_loop: lr must be a positive finite number, got {schedule.lr}")
    opt = torch.optim.Adam(params, lr=schedule.lr, betas=(0.9, 0.99))
    if optimizer_state is not None:
        opt.load_state_dict(optimizer_state)
    if on_optimizer is not None:
        on_optimizer(opt)  # e.g. a checkpoint callback that saves the Adam state too
    t0 = time.perf_counter()
    history: list[dict] = []
    skipped = bad_run = 0
    stopped: Literal["steps", "time"] = "steps"
    done = start_step
    snap = None
    for step in range(start_step, schedule.steps):
        gen = torch.Generator().manual_seed(schedule.seed * 1_000_003 + step)
        opt.zero_grad(set_to_none=True)
        loss, terms = objective(step, gen)
        bad = not bool(torch.isfinite(loss.detach()).all())
        if not bad:
            loss.backward()
            bad = not _finite_grads(params)
        if bad:
            skipped += 1
            bad_run += 1
            opt.zero_grad(set_to_none=True)
            if bad_run >= 10:  # (module doc)
                which = [k for k, v in terms.items() if not math.isfinite(float(v))]
                raise FloatingPointError(
                    f"co-design step {step}: loss or gradient not finite for {bad_run} steps in a row"
                    + (f" (non-finite terms: {', '.join(which)})" if which else "")
                    + "; lower optimize.lr or check the estimator's outputs"
                )
        else:
            bad_run = 0
            opt.step()
        elapsed = time.perf_counter() - t0
        rec = {"step": step, "loss": float(loss.detach()), "elapsed_s": elapsed, "skipped": bad,
               **{k: float(v) for k, v in terms.items()}}
        history.append(rec)
        snap = StepSnapshot(step=step, progress=(step + 1) / schedule.steps, loss=rec["loss"], psnr=float("nan"),
                            elapsed=elapsed, lr=opt.param_groups[0]["lr"],
                            extras=MappingProxyType({k: float(v) for k, v in terms.items()} | {"skipped": float(bad)}))
        for cb in callbacks:
            cb.on_step(snap)
        done = step + 1
        if schedule.max_seconds and elapsed >= schedule.max_seconds:
            stopped = "time"
            break
    call_end(callbacks, snap if schedule.steps > start_step else None)
    return CodesignResult(
        steps_done=done, elapsed_s=time.perf_counter() - t0, stopped=stopped, skipped_steps=skipped,
        history=history, optimizer_state=opt.state_dict(),
    )
