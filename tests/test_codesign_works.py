"""Co-design works, and its loop is safe: tests that fail when the promise breaks.

* On the analytic stand-in scene (a soft ball in front of photos) with a frozen per-pixel "estimator" that
  misses the ball's colours (it wants a red channel above 0.92), a perturbation optimised
  with the real objective (cached renders, jitter, task loss, ΔE budget) makes the estimator find the ball in
  a frame it never saw: held-out IoU rises from below 0.1 to above 0.6, and the loss falls.
* The loop skips a non-finite step, raises after ten in a row, and a run resumed from its checkpoint state
  ends exactly where an unbroken run ends.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from codesign.adapters.preprocessing import TaskOutput
from codesign.fields.perturbation import PerturbationField, PerturbedField
from codesign.metrics import iou
from codesign.objectives import task_loss
from codesign.optim.constraints import Budget, DeltaE2000Budget
from codesign.optim.loop import LoopSchedule, codesign_loop
from codesign.optim.problem import CodesignObjective, EOTSettings, ObjectiveFrames, ObjectiveRender, PhotometricJitter
from codesign.render.composite import render_frame
from tests._fields_standin import AABB, Ball, make_frame


class _RedFinder:
    """Per-pixel 'segmenter': logit = 30 (r − 0.92). The ball (r ≤ 0.9) is missed; a redder ball is found."""

    task = "segmentation"

    def predict(self, x: torch.Tensor) -> TaskOutput:
        z = 30.0 * (x[:, 0] - 0.92)
        return TaskOutput("segmentation", torch.sigmoid(z), F.logsigmoid(z), F.logsigmoid(-z))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.predict(x).prob


pytestmark = pytest.mark.usefixtures("one_thread")


def _heldout_iou(base, pert, frame, est) -> float:
    field = base if pert is None else PerturbedField(base, pert)
    with torch.no_grad():
        fr = render_frame(field, frame, aabb=AABB, renderer_kwargs={"n_samples": 32})
        return float(iou(est(fr.image.permute(2, 0, 1)[None]), frame.mask[None])[0])


def test_co_design_makes_a_missing_estimator_find_the_object_on_an_unseen_frame():
    base, est = Ball(view_dep=False), _RedFinder()
    train = [make_frame(48, 40, shift_x=s, seed=i) for i, s in enumerate((-0.15, 0.0, 0.15))]
    held = make_frame(48, 40, shift_x=0.08, seed=7)
    pert = PerturbationField(AABB)
    obj = CodesignObjective(
        perturbation=pert, base=base, frames=ObjectiveFrames(train, heldout=[held]), estimator=est,
        task_loss=lambda out, t: task_loss("bce", out, t), budget=Budget(delta_e=DeltaE2000Budget(weight=0.01)),
        render=ObjectiveRender(AABB, {"n_samples": 32}),
        eot=EOTSettings(batch_frames=2, jitter_variants=2, pose_jitter_deg=1.0, pose_jitter_m=0.002,
                        photometric=PhotometricJitter(brightness=0.05, contrast=0.05)))
    before = _heldout_iou(base, None, held, est)
    res = codesign_loop(pert.parameters(), obj, LoopSchedule(150, lr=0.03))
    after = _heldout_iou(base, pert, held, est)
    first = sum(h["task_loss"] for h in res.history[:5]) / 5
    last = sum(h["task_loss"] for h in res.history[-5:]) / 5
    assert before < 0.1 and after > 0.6, (before, after)
    assert last < 0.5 * first
    assert res.skipped_steps == 0


def _quadratic(bad_steps: set[int] = frozenset()):
    w = torch.nn.Parameter(torch.tensor([3.0, -2.0]))

    def objective(step, gen):
        noise = torch.randn(2, generator=gen) * 0.01
        loss = ((w - noise) ** 2).sum()
        if step in bad_steps:
            loss = loss * float("nan")
        return loss, {"task": float(loss.detach())}

    return w, objective


def test_a_non_finite_step_is_skipped_and_ten_in_a_row_raise():
    w, obj = _quadratic({3})
    res = codesign_loop([w], obj, LoopSchedule(8, lr=0.1))
    assert res.skipped_steps == 1 and res.steps_done == 8 and bool(torch.isfinite(w).all())
    assert [h["skipped"] for h in res.history].count(True) == 1
    w, obj = _quadratic(set(range(2, 40)))
    with pytest.raises(FloatingPointError, match="not finite for 10 steps in a row"):
        codesign_loop([w], obj, LoopSchedule(40, lr=0.1))


def test_a_resumed_loop_ends_where_an_unbroken_one_ends():
    w1, obj1 = _quadratic()
    codesign_loop([w1], obj1, LoopSchedule(20, lr=0.1, seed=5))
    w2, obj2 = _quadratic()
    half = codesign_loop([w2], obj2, LoopSchedule(9, lr=0.1, seed=5))
    state = {k: v for k, v in half.optimizer_state.items()}
    w3, obj3 = _quadratic()
    with torch.no_grad():
        w3.copy_(w2)
    codesign_loop([w3], obj3, LoopSchedule(20, lr=0.1, seed=5), start_step=half.steps_done, optimizer_state=state)
    assert torch.equal(w3, w1)
