"""The co-design stage: optimise the perturbation on the optimisation frames, then score it on held-out frames.

The co-design problem (:func:`optimise_perturbation`): a zero-initialised perturbation field
(:func:`make_perturbation`) on the frozen base field, the estimator's task loss (:func:`task_loss`) plus the
budget on the change (:func:`make_budget`), in expectation over poses and colour jitter
(:class:`codesign.optim.problem.CodesignObjective`), by Adam (:func:`codesign.optim.loop.codesign_loop`).

Inputs: the base field, the optimisation and held-out frames, the estimator, the held-out scores before (the
unperturbed base render). Outputs: ``checkpoints/perturbation.pt`` (the perturbation, Adam's state, the step:
written every 10 steps or 20 s, so a killed run continues where it stopped), ``history.json``, the held-out
composites after (``images/heldout_NN_after.png``); metrics ``optimize.*``, ``timing.optimize*``,
``heldout.after.*``, ``heldout.per_frame.*``, ``heldout.wilcoxon_p``, ``change.*``. A done stage loads the
perturbation from its checkpoint.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor, nn

from codesign.base_field import BaseModel
from codesign.data.types import Frame
from codesign.errors import InputError
from codesign.io import load_checkpoint, save_checkpoint
from codesign.optim.eot import LightJitter
from codesign.optim.loop import LoopSchedule, codesign_loop
from codesign.optim.problem import (CodesignObjective, EOTSettings, ObjectiveFrames, ObjectiveRender,
                                   PhotometricJitter)
from codesign.progress import say
from codesign.runfolder import RunFolder, write_json
from codesign.scene import Scene, target_region
from codesign.scoring import change_size, frames_tensors, heldout_scores, paired_score, save_images, wilcoxon
from codesign.stages import Stage

__all__ = [
    "CodesignStage",
    "CodesignResult",
    "task_loss",
    "make_perturbation",
    "make_budget",
    "optimise_perturbation",
    "load_perturbation",
]


def task_loss(kind: str, task: str, fp_weight: float = 1.0, balance_parts: bool = False,
              part_softmax: float = 0.0) -> Callable[[Tensor, Tensor], Tensor]:
    """The task loss ``(estimator output, target) -> loss`` of ``optimize.loss`` for the estimator's task
    (``fp_weight``, ``balance_parts``, ``part_softmax``: the bce loss's options, :func:`codesign.objectives.bce_loss`)."""
    from codesign.objectives import TASK_LOSSES, default_loss, part_labels
    from codesign.objectives import task_loss as _loss

    kind = default_loss(task) if kind == "auto" else kind
    if kind not in TASK_LOSSES[task]:
        raise InputError(f"optimize.loss = {kind!r} does not apply to a {task} estimator; use one of "
                         f"{', '.join(TASK_LOSSES[task])} (or 'auto')")
    kw = {"fp_weight": fp_weight} if kind == "bce" else {}
    if kind == "bce" and balance_parts:
        return lambda out, target: _loss(kind, out, target, parts=part_labels(target), part_softmax=part_softmax, **kw)
    return lambda out, target: _loss(kind, out, target, **kw)


def make_perturbation(scene: Scene, aabb: Tensor) -> nn.Module:
    """A fresh (zero) perturbation field of the scene's ``[optimize]`` mode, over ``aabb``."""
    from codesign.fields.perturbation import PerturbationField, PerturbationSchedule

    o = scene.cfg.optimize
    kw = {"mode": o.mode, "schedule": PerturbationSchedule(coarse_to_fine=o.coarse_to_fine)}
    if o.linf > 0:
        kw["max_change"] = o.linf
    return PerturbationField(aabb, **kw)


def make_budget(scene: Scene):
    """The budget on the change (``[optimize]`` lam, delta_e_*, tv_weight, palette_weight)."""
    from codesign.optim.constraints import Budget, DeltaE2000Budget, PerturbationNorm, PrintGamutPenalty, TotalVariation

    o = scene.cfg.optimize
    terms: dict[str, Any] = {}
    if o.lam > 0:
        terms["norm"] = PerturbationNorm(weight=o.lam, reduce=o.norm_reduce)
    if o.delta_e_weight > 0:
        terms["delta_e"] = DeltaE2000Budget(weight=o.delta_e_weight, max_mean=o.delta_e_max or None,
                                            max_pixel=o.delta_e_pixel_max or None)
    if o.tv_weight > 0:
        terms["tv"] = TotalVariation(weight=o.tv_weight, on="grid")
    if o.palette_weight > 0:
        terms["gamut"] = PrintGamutPenalty(weight=o.palette_weight)
    return Budget(**terms)


def _objective_settings(scene: Scene, base: BaseModel, aabb: Tensor) -> tuple[ObjectiveRender, EOTSettings]:
    """The co-design objective's render and EOT settings from the scene's ``[optimize]`` table and target region."""
    o, region = scene.cfg.optimize, target_region(scene)
    render = ObjectiveRender(aabb, base.renderer_kwargs(), o.composite, o.use_cache, o.rays_per_step, o.crop_scale)
    return render, EOTSettings(o.batch_frames, o.jitter_variants, o.pose_jitter_deg, o.pose_jitter_m,
                               PhotometricJitter(o.brightness, o.contrast, o.white_balance, o.noise_std),
                               LightJitter(p=o.light_jitter), scene.cfg.scene.seed,
                               None if region is None else (lambda f: region(f.K, f.obj2cam)))


class _CheckpointEvery:
    """Co-design callback: checkpoint every ``every`` steps or ``seconds`` of wall time, whichever comes first."""

    def __init__(self, fn: Callable[[int, float], None], every: int, seconds: float) -> None:
        self.fn, self.every, self.seconds = fn, every, seconds
        self.last = time.perf_counter()

    def on_step(self, s) -> None:
        now = time.perf_counter()
        if (s.step + 1) % self.every == 0 or now - self.last >= self.seconds:
            self.fn(s.step + 1, s.elapsed)
            self.last = now


class _Progress:
    def __init__(self, total: int, quiet: bool) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(total=total, desc="co-design", disable=quiet, leave=False, file=sys.stderr)

    def on_step(self, s) -> None:
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{s.loss:.3f}", iou=f"{s.extras.get('train_iou', float('nan')):.2f}")

    def on_end(self, s) -> None:
        self.bar.close()


class _Record:
    """Keeps the steps of the current run so a checkpoint can carry the history so far."""

    def __init__(self, holder: dict) -> None:
        self.holder = holder
        holder.setdefault("live", [])

    def on_step(self, s) -> None:
        self.holder["live"].append({"step": s.step, "loss": s.loss, "elapsed_s": s.elapsed, **dict(s.extras)})


class _SetProgress:
    """Coarse-to-fine Δ: opens the perturbation's finer levels as the run progresses (a schedule callback)."""

    def __init__(self, pert) -> None:
        self.pert = pert

    def on_step(self, s) -> None:
        self.pert.set_progress(s.progress)


def optimise_perturbation(
    scene: Scene, base: BaseModel, aabb: Tensor, frames: list[Frame], estimator, *, checkpoint: Path | None = None,
    quiet: bool = False, heldout: list[Frame] = (),
) -> tuple[nn.Module, dict, list[dict]]:
    """Optimise a fresh zero-initialised perturbation on ``frames``; returns (perturbation, metrics, history).

    With a ``checkpoint`` path (a file of the run folder, e.g. ``checkpoints/perturbation.pt``) the perturbation,
    Adam's state, the step, the elapsed time and the history are checkpointed atomically there (every 10 steps or
    20 s), and when the file exists (only a resumed run has it: a new run folder starts empty) the optimisation
    continues where it stopped.
    """
    o = scene.cfg.optimize
    seed = scene.cfg.scene.seed
    torch.manual_seed(seed)
    pert = make_perturbation(scene, aabb)
    total = o.steps
    start, opt_state, past_s, history, n_variants = 0, None, 0.0, [], 0
    ckpt = checkpoint
    if ckpt is not None and ckpt.exists():
        st = load_checkpoint(ckpt)
        pert.load_state_dict(st["perturbation"])
        start, opt_state = int(st["step"]), st["optimizer"] or None
        n_variants = int(st.get("variants", 0))
        past_s, history = float(st.get("elapsed_s", 0.0)), list(st.get("history", []))
        say(quiet, f"resuming co-design at step {start}/{total}")
    t0 = time.perf_counter()
    if start < total:
        render, eot = _objective_settings(scene, base, aabb)
        objective = CodesignObjective(
            perturbation=pert, base=base.field, frames=ObjectiveFrames(frames, heldout=heldout), estimator=estimator,
            task_loss=task_loss(o.loss, getattr(estimator, "task", "segmentation"), o.fp_weight, o.balance_parts,
                                o.part_softmax),
            budget=make_budget(scene), render=render, eot=eot)
        n_variants = len(objective.variants)
    t_prep = time.perf_counter() - t0
    holder: dict = {"history": history}

    def save(step: int, elapsed: float) -> None:
        if ckpt is not None:
            save_checkpoint(ckpt, {"perturbation": pert.state_dict(), "step": step, "elapsed_s": past_s + elapsed,
                                   "variants": n_variants,
                                   "history": holder["history"] + holder.get("live", []),
                                   "optimizer": holder["opt"].state_dict() if "opt" in holder else {}})

    callbacks: list = [_Progress(total - start, quiet), _Record(holder)]
    if getattr(pert, "coarse_to_fine", False):
        callbacks.insert(0, _SetProgress(pert))
    if ckpt is not None:
        callbacks.append(_CheckpointEvery(save, every=10, seconds=20.0))
    skipped, stopped, elapsed = 0, "steps", 0.0
    if start < total:
        res = codesign_loop(pert.parameters(), objective, LoopSchedule(total, o.lr, o.max_seconds, seed),
                            callbacks=callbacks, start_step=start, optimizer_state=opt_state,
                            on_optimizer=lambda opt: holder.__setitem__("opt", opt))
        history = history + res.history
        start, skipped, stopped, elapsed = res.steps_done, res.skipped_steps, res.stopped, res.elapsed_s
        holder["history"], holder["live"] = history, []
        save(start, elapsed)
    pert.eval().requires_grad_(False)
    metrics = {"timing.optimize_s": past_s + elapsed, "timing.optimize_prep_s": t_prep, "optimize.steps": start,
               "optimize.skipped_steps": skipped, "optimize.stopped": stopped, "optimize.variants": n_variants}
    return pert, metrics, history


def load_perturbation(scene: Scene, aabb: Tensor, path) -> nn.Module:
    """The perturbation saved in a co-design checkpoint (:func:`optimise_perturbation`), frozen."""
    pert = make_perturbation(scene, aabb)
    pert.load_state_dict(load_checkpoint(path)["perturbation"])
    return pert.eval().requires_grad_(False)


@dataclass
class CodesignResult:
    """What the later stages take from co-design: the perturbation, and the held-out IoU gain it gave on the
    NeRF composites (after minus before; the cross-check's transfer ratio divides by it)."""

    perturbation: nn.Module
    nerf_gain: float


@dataclass
class CodesignStage(Stage):
    """Optimise the perturbation and score it on the held-out frames; the result is a :class:`CodesignResult`."""

    name = "codesign"
    outputs = ("checkpoints/perturbation.pt", "history.json")

    scene: Scene
    base: BaseModel
    aabb: Tensor
    train_frames: list[Frame]
    heldout: list[Frame]
    estimator: Any
    before: tuple[Tensor, dict] | tuple[None, None]  # (composites, score_frames) of the base render; (None, None) when done
    quiet: bool = False

    def compute(self, run: RunFolder) -> tuple[CodesignResult, dict[str, Any]]:
        from codesign.fields.perturbation import PerturbedField

        scene, base, aabb, heldout = self.scene, self.base, self.aabb, self.heldout
        pert, metrics, history = optimise_perturbation(scene, base, aabb, self.train_frames, self.estimator,
                                                       checkpoint=run.file(self.outputs[0]),
                                                       quiet=self.quiet, heldout=heldout)
        write_json(run.file("history.json"), history)
        before_img, before = self.before
        task = getattr(self.estimator, "task", "segmentation")
        after_img, after = heldout_scores(scene, base, aabb, heldout, self.estimator, PerturbedField(base.field, pert))
        change = change_size(before_img, after_img, frames_tensors(heldout)[1])
        metrics |= {
            "heldout.after.iou": float(after["iou"].mean()), "heldout.after.mean_prob": float(after["mean_prob"].mean()),
            "heldout.after.success_rate": float(after["success"].mean()),
            "heldout.per_frame.before_iou": before["iou"].tolist(), "heldout.per_frame.after_iou": after["iou"].tolist(),
            "heldout.per_frame.before_success": before["success"].tolist(),
            "heldout.per_frame.after_success": after["success"].tolist(),
            "heldout.per_frame.before_mean_prob": before["mean_prob"].tolist(),
            "heldout.per_frame.after_mean_prob": after["mean_prob"].tolist(),
            "heldout.wilcoxon_p": wilcoxon(paired_score(after, task), paired_score(before, task)),
            **change,
        }
        save_images(run, "after", heldout, after_img, after["prob"])
        say(self.quiet, f"held-out after: success rate {after['success'].mean():.3f}, IoU {after['iou'].mean():.3f}; "
                        f"mean ΔE2000 {change['change.delta_e2000.mean']:.2f}")
        return CodesignResult(pert, float(after["iou"].mean() - before["iou"].mean())), metrics

    def load(self, run: RunFolder) -> CodesignResult:
        pert = load_perturbation(self.scene, self.aabb, run.path / self.outputs[0])
        iou = run.metrics()["heldout"]
        # The means were float32 (score_frames) written as exact decimals: the gain is recomputed as compute() made it.
        gain = np.float32(iou["after"]["iou"]) - np.float32(iou["before"]["iou"])
        return CodesignResult(pert, float(gain))
