"""Task metrics on an estimator's output (no gradients): did the frozen model succeed?

Segmentation metrics take ``prob`` (B, H, W) in [0, 1] and a ``target`` mask (B, H, W); classification takes
``probs`` (B, C). Every metric returns one float value per image, shape (B,); average them yourself.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

__all__ = ["iou", "mean_prob_inside", "accuracy", "top1"]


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
