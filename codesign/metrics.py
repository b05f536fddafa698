"""Task metrics on an estimator's output (no gradients): did the frozen model succeed?

Segmentation metrics take ``prob`` (B, H, W) in [0, 1] and a ``target`` mask (B, H, W); classification takes
``probs`` (B, C). Every metric returns one float value per image, shape (B,); average them yourself.

:func:`task_scores` is the one success criterion per task, with the same keys for every task:

* ``success``: 1 where the estimator succeeds: segmentation IoU ≥ 0.5; detection a target-class box with
  IoU ≥ 0.5 against the object's true box (from the mask) and score ≥ the card's threshold; classification
  top-1 is the target class;
* ``mean_prob``: the soft score: mean target probability inside the mask; the best score among boxes with
  IoU ≥ 0.5; the target-class probability;
* ``iou``: mask IoU at 0.5; the best IoU among boxes at or above the threshold (0 if none); for
  classification the same as ``success``.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

__all__ = ["iou", "mean_prob_inside", "accuracy", "top1", "task_scores", "SUCCESS_IOU", "output_image"]

SUCCESS_IOU = 0.5
"""IoU at which a segmentation or a detection counts as a success."""


def _check(prob: Tensor, target: Tensor, name: str) -> None:
    if prob.ndim != 3 or target.shape != prob.shape:
        raise ValueError(f"{name}: prob (B, H, W) and target of the same shape expected, got {tuple(prob.shape)} "
                         f"and {tuple(target.shape)}")


@torch.no_grad()
def iou(prob: Float[Tensor, "b h w"], target: Float[Tensor, "b h w"], threshold: float = 0.5) -> Tensor:
    """Intersection over union of ``prob > threshold`` with ``target > 0.5``, per image (1 when both are empty)."""
    _check(prob, target, "iou")
    pred, tgt = prob > threshold, target > 0.5
    inter = (pred & tgt).sum((1, 2)).to(torch.float64)
    union = (pred | tgt).sum((1, 2)).to(torch.float64)
    return torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(union)).to(prob.dtype)


@torch.no_grad()
def mean_prob_inside(prob: Float[Tensor, "b h w"], target: Float[Tensor, "b h w"]) -> Tensor:
    """Mean predicted probability over the target's pixels, per image (0 for an empty target)."""
    _check(prob, target, "mean_prob_inside")
    w = (target > 0.5).to(prob.dtype)
    return (prob * w).sum((1, 2)) / w.sum((1, 2)).clamp_min(1)


@torch.no_grad()
def top1(probs: Float[Tensor, "b c"]) -> Tensor:
    """Predicted class per image (B,) long."""
    if probs.ndim != 2:
        raise ValueError(f"top1: probs must be (B, C), got shape {tuple(probs.shape)}")
    return probs.argmax(1)


@torch.no_grad()
def accuracy(probs: Float[Tensor, "b c"], target: int | Tensor) -> Tensor:
    """1.0 where the top-1 class is ``target`` (an index or (B,) indices), else 0.0, per image."""
    tgt = torch.as_tensor(target, device=probs.device, dtype=torch.long).expand(probs.shape[0])
    return (top1(probs) == tgt).to(probs.dtype)


@torch.no_grad()
def task_scores(out, masks: Float[Tensor, "b h w"]) -> dict[str, Tensor]:
    """Per-image ``success``, ``mean_prob`` and ``iou`` (B,) of an estimator's TaskOutput (module doc)."""
    from codesign.objectives import box_iou, boxes_from_masks

    if out.task == "segmentation":
        i = iou(out.prob, masks)
        return {"success": (i >= SUCCESS_IOU).to(i.dtype), "mean_prob": mean_prob_inside(out.prob, masks), "iou": i}
    if out.task == "classification":
        acc = accuracy(out.prob, out.target)
        return {"success": acc, "mean_prob": out.prob[:, out.target], "iou": acc}
    if out.task == "detection":
        gt, valid = boxes_from_masks(masks)
        b = out.prob.shape[0]
        if out.boxes.shape[1] == 0:
            z = torch.zeros(b)
            return {"success": z, "mean_prob": z, "iou": z}
        ious = box_iou(out.boxes.float(), gt.to(out.boxes.device)) * valid[:, None].to(out.boxes.device)
        score = out.prob.float()
        hit = ious >= SUCCESS_IOU
        kept = score >= out.threshold
        success = (hit & kept).any(1).float()
        best_score = torch.where(hit, score, torch.zeros_like(score)).amax(1)
        best_iou = torch.where(kept, ious, torch.zeros_like(ious)).amax(1)
        return {"success": success.cpu(), "mean_prob": best_score.cpu(), "iou": best_iou.cpu()}
    raise ValueError(f"task_scores: unknown task {out.task!r}")


@torch.no_grad()
def output_image(out, index: int, height: int, width: int, floor: float = 0.05) -> Tensor:
    """(H, W) picture of what the estimator says about image ``index``: segmentation its probability map; detection
    every box with score ≥ ``floor`` filled with its score (the highest where boxes overlap); classification the
    target-class probability everywhere."""
    if out.task == "segmentation":
        return out.prob[index].float()
    if out.task == "classification":
        return torch.full((height, width), float(out.prob[index, out.target]))
    canvas = torch.zeros(height, width)
    if out.boxes is None or out.boxes.shape[1] == 0:
        return canvas
    for (x1, y1, x2, y2), p in zip(out.boxes[index].float().tolist(), out.prob[index].float().tolist()):
        if p < floor:
            continue
        c1, r1 = max(0, int(round(x1))), max(0, int(round(y1)))
        c2, r2 = min(width, int(round(x2))), min(height, int(round(y2)))
        if c2 > c1 and r2 > r1:
            canvas[r1:r2, c1:c2] = torch.clamp_min(canvas[r1:r2, c1:c2], p)
    return canvas
