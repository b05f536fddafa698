"""Task losses and metrics: values on hand-made cases, gradients, dispatch, errors."""

from __future__ import annotations

import math

import pytest
import torch

from codesign.metrics import accuracy, iou, mean_prob_inside, top1
from codesign.objectives import bce_loss, class_ce_loss, dice_loss, miss_loss, part_labels, soft_iou_loss, task_loss
from tests._unchecked import unchecked


def _case():
    target = torch.zeros(2, 4, 4)
    target[:, 1:3, 1:3] = 1  # 4 target pixels per image
    prob = torch.full((2, 4, 4), 0.1)
    prob[0, 1:3, 1:3] = 0.9
    prob[1, 1, 1] = 0.8
    return prob, target


def test_miss_loss_is_seed001_eq2():
    prob, target = _case()
    per = miss_loss(prob, target, reduction="none")
    assert torch.allclose(per, torch.tensor([0.1, (0.2 + 3 * 0.9) / 4]))
    assert torch.allclose(miss_loss(prob, target), per.mean())
    # N random target pixels: on a constant-inside image any subset gives the same value
    assert torch.allclose(miss_loss(prob[:1], target[:1], n_pixels=7, generator=torch.Generator().manual_seed(0)),
                          torch.tensor(0.1))
    g = torch.Generator().manual_seed(0)
    sub = miss_loss(prob[1:], target[1:], n_pixels=20000, generator=g)
    assert abs(float(sub) - float(per[1])) < 0.01
    assert float(miss_loss(prob, torch.zeros_like(target))) == 0.0  # empty target contributes 0


def test_overlap_losses():
    prob, target = _case()
    inter0, union0 = 4 * 0.9, 4 * 0.9 + 12 * 0.1 + 4 * 1 - 4 * 0.9
    assert torch.allclose(soft_iou_loss(prob, target, reduction="none")[0], torch.tensor(1 - inter0 / union0))
    assert torch.allclose(dice_loss(prob, target, reduction="none")[0], torch.tensor(1 - 2 * 3.6 / (3.6 + 1.2 + 4)))
    perfect = target.clone()
    assert float(soft_iou_loss(perfect, target)) == pytest.approx(0.0, abs=1e-7)
    assert float(dice_loss(perfect, target)) == pytest.approx(0.0, abs=1e-7)
    # both empty: a perfect match
    assert float(soft_iou_loss(torch.zeros(1, 3, 3), torch.zeros(1, 3, 3))) == 0.0


def test_bce_penalises_false_positives_outside():
    prob, target = _case()
    base = bce_loss(prob, target, fp_weight=0.0, reduction="none")
    assert torch.allclose(base[0], -torch.log(torch.tensor(0.9)))
    fp = bce_loss(prob, target, fp_weight=2.0, reduction="none")
    assert torch.allclose(fp[0] - base[0], -2 * torch.log(torch.tensor(0.9)))
    assert torch.isfinite(bce_loss(torch.ones(1, 2, 2), torch.zeros(1, 2, 2)))  # saturated: finite


def test_bce_balance_parts_weighs_each_word_alike():
    # two words: a large one found (p 0.9 on 60 px) and a small one missed (p 1e-3 on 12 px)
    target = torch.zeros(1, 20, 30)
    target[0, 2:6, 2:17] = 1
    target[0, 12:15, 20:24] = 1
    prob = torch.full((1, 20, 30), 0.01)
    prob[0, 2:6, 2:17] = 0.9
    prob[0, 12:15, 20:24] = 1e-3
    parts = part_labels(target)
    assert sorted(int((parts == k).sum()) for k in (1, 2)) == [12, 60] and int(parts.max()) == 2
    pooled = bce_loss(prob, target, fp_weight=0.0)
    balanced = bce_loss(prob, target, fp_weight=0.0, parts=parts)
    lo, hi = -math.log(0.9), -math.log(1e-3)
    assert float(pooled) == pytest.approx((60 * lo + 12 * hi) / 72, rel=1e-5)
    assert float(balanced) == pytest.approx((lo + hi) / 2, rel=1e-5)  # the missed word weighs half, not 1/6
    # the soft maximum over parts: τ·log mean exp(L/τ), between the mean and the worst word
    soft = bce_loss(prob, target, fp_weight=0.0, parts=parts, part_softmax=1.0)
    assert float(soft) == pytest.approx(math.log((math.exp(lo) + math.exp(hi)) / 2), rel=1e-5)
    assert float(bce_loss(prob, target, fp_weight=0.0, parts=parts, part_softmax=0.01)) == pytest.approx(hi, rel=1e-2)
    # an image with no target: finite, with a finite gradient
    p0 = prob.clone().requires_grad_(True)
    empty = torch.zeros_like(target)
    bce_loss(p0, empty, parts=part_labels(empty), part_softmax=1.0).backward()
    assert torch.isfinite(p0.grad).all()
    # one part: the same as pooling; the task_loss the scene builds passes the parts
    one = target.clone()
    one[0, 12:15, 20:24] = 0
    assert torch.allclose(bce_loss(prob, one, parts=part_labels(one)), bce_loss(prob, one))
    from codesign.stages.codesign import task_loss as scene_loss

    assert torch.allclose(scene_loss("bce", "segmentation", 0.0, balance_parts=True)(prob, target), balanced)
    assert torch.allclose(scene_loss("bce", "segmentation", 0.0, balance_parts=True, part_softmax=1.0)(prob, target), soft)
    with unchecked(), pytest.raises(ValueError, match="parts must match"):
        bce_loss(prob, target, parts=parts[:, :10])


def test_class_ce_and_dispatch():
    probs = torch.tensor([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8]])
    assert torch.allclose(class_ce_loss(probs, 0, reduction="none"), -torch.log(probs[:, 0]))
    assert torch.allclose(task_loss("ce", probs, torch.tensor([0, 2])), -torch.log(torch.tensor([0.7, 0.8])).mean())
    prob, target = _case()
    for kind, fn in (("miss", miss_loss), ("soft_iou", soft_iou_loss), ("dice", dice_loss), ("bce", bce_loss)):
        assert torch.allclose(task_loss(kind, prob, target), fn(prob, target))
    with unchecked(), pytest.raises(ValueError, match="unknown kind 'hinge'"):
        task_loss("hinge", prob, target)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="target class 3 outside 0..2"):
        class_ce_loss(probs, 3)
    with unchecked(), pytest.raises(ValueError, match="target mask shape"):
        miss_loss(prob, target[:, :3])


@pytest.mark.parametrize("kind", ["miss", "soft_iou", "dice", "bce"])
def test_losses_gradcheck_float64(kind):
    torch.manual_seed(0)
    prob = (torch.rand(2, 3, 3, dtype=torch.float64) * 0.8 + 0.1).requires_grad_(True)
    target = (torch.rand(2, 3, 3, dtype=torch.float64) > 0.4).double()
    assert torch.autograd.gradcheck(lambda p: task_loss(kind, p, target), (prob,))


def test_metrics():
    prob, target = _case()
    assert torch.allclose(iou(prob, target), torch.tensor([1.0, 0.25]))
    assert torch.allclose(mean_prob_inside(prob, target), torch.tensor([0.9, 0.275]))
    assert float(iou(torch.zeros(1, 2, 2), torch.zeros(1, 2, 2))[0]) == 1.0
    probs = torch.tensor([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8]])
    assert top1(probs).tolist() == [0, 2]
    assert accuracy(probs, 2).tolist() == [0.0, 1.0]
    p = prob.clone().requires_grad_(True)
    assert not iou(p, target).requires_grad  # metrics never build a graph


def test_auto_picks_the_tasks_loss():
    """optimize.loss = "auto" (the default) reaches code that calls task_loss with the config's value as is."""
    prob = torch.full((1, 4, 4), 0.3)
    target = torch.ones(1, 4, 4)
    assert torch.allclose(task_loss("auto", prob, target), bce_loss(prob, target))
    probs = torch.tensor([[0.7, 0.3]])
    assert torch.allclose(task_loss("auto", probs, 0), class_ce_loss(probs, 0))
