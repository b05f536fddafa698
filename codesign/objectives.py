"""Task losses on an estimator's output: the quantity the co-design lowers so the frozen model succeeds.

Segmentation losses take ``prob`` (B, H, W) in [0, 1] (the estimator's target-channel probability) and a
``target`` mask (B, H, W) in {0, 1} (the object's ground-truth mask in the frame); classification takes
``probs`` (B, C) and a target class. All return a scalar (mean over the batch) or, with
``reduction="none"``, one value per image (B,). Differentiable in ``prob``.

* :func:`miss_loss` — seed 001 eq. 2: ``L = 1/N Σ_i (1 − Ẑ_i)`` over the target's pixels i (all of them, or
  ``n_pixels`` drawn uniformly at random per image, as the paper samples N = 12000 rays from the mask).
* :func:`soft_iou_loss` — ``1 − Σ p t / Σ (p + t − p t)``; :func:`dice_loss` — ``1 − 2 Σ p t / (Σ p + Σ t)``.
* :func:`bce_loss` — binary cross-entropy inside the target plus ``fp_weight`` × BCE outside it (false
  positives), each averaged over its own pixels.
* :func:`class_ce_loss` — ``−log p_target``.
* :func:`task_loss` — dispatch by name.
"""

from __future__ import annotations

from typing import Literal, get_args

import torch
from jaxtyping import Float
from torch import Tensor
from typing_extensions import assert_never

__all__ = ["LossKind", "miss_loss", "soft_iou_loss", "dice_loss", "bce_loss", "class_ce_loss", "task_loss"]

LossKind = Literal["miss", "soft_iou", "dice", "bce", "ce"]
Reduction = Literal["mean", "none"]

# Probabilities are clamped this far from 0 and 1 before log(): float32 log(1e-7) ≈ -16 stays finite while
# the clamp changes no probability a float32 sigmoid can resolve away from saturation.
_LOG_EPS = 1e-7


def _check_seg(prob: Tensor, target: Tensor, name: str) -> None:
    if prob.ndim != 3:
        raise ValueError(f"{name}: prob must be (B, H, W) probabilities, got shape {tuple(prob.shape)}")
    if target.shape != prob.shape:
        raise ValueError(f"{name}: target mask shape {tuple(target.shape)} != prob shape {tuple(prob.shape)}")


def _reduce(per_image: Tensor, reduction: Reduction) -> Tensor:
    if reduction == "mean":
        return per_image.mean()
    if reduction == "none":
        return per_image
    assert_never(reduction)


def miss_loss(prob: Float[Tensor, "b h w"], target: Float[Tensor, "b h w"], *, n_pixels: int | None = None,
              generator: torch.Generator | None = None, reduction: Reduction = "mean") -> Tensor:
    """Seed 001 eq. 2: mean of ``1 − p`` over the target's pixels (or ``n_pixels`` random ones per image).

    An image with an empty target contributes 0. With ``n_pixels``, pixels are drawn uniformly with
    replacement from each image's target (the sample indices get no gradient; ``generator`` seeds them).
    """
    _check_seg(prob, target, "miss_loss")
    inside = target > 0.5
    if n_pixels is None:
        w = inside.to(prob.dtype)
        return _reduce(((1 - prob) * w).sum((1, 2)) / w.sum((1, 2)).clamp_min(1.0), reduction)
    if n_pixels < 1:
        raise ValueError(f"miss_loss: n_pixels must be >= 1, got {n_pixels}")
    flat_p = prob.flatten(1)
    flat_in = inside.flatten(1).to(prob.dtype)
    out = []
    for b in range(prob.shape[0]):
        if flat_in[b].sum() == 0:
            out.append(prob.new_zeros(()))
            continue
        idx = torch.multinomial(flat_in[b].cpu(), n_pixels, replacement=True, generator=generator).to(prob.device)
        out.append((1 - flat_p[b, idx]).mean())
    return _reduce(torch.stack(out), reduction)


def soft_iou_loss(prob: Float[Tensor, "b h w"], target: Float[Tensor, "b h w"], *, reduction: Reduction = "mean") -> Tensor:
    """``1 − Σ p t / Σ (p + t − p t)`` per image (0 when both are empty)."""
    _check_seg(prob, target, "soft_iou_loss")
    t = target.to(prob.dtype)
    inter = (prob * t).sum((1, 2))
    union = (prob + t - prob * t).sum((1, 2))
    # An empty union means prediction and target are both empty: a perfect match, loss 0.
    iou = torch.where(union > 0, inter / union.clamp_min(torch.finfo(prob.dtype).eps), torch.ones_like(union))
    return _reduce(1 - iou, reduction)


def dice_loss(prob: Float[Tensor, "b h w"], target: Float[Tensor, "b h w"], *, reduction: Reduction = "mean") -> Tensor:
    """``1 − 2 Σ p t / (Σ p + Σ t)`` per image (0 when both are empty)."""
    _check_seg(prob, target, "dice_loss")
    t = target.to(prob.dtype)
    num = 2 * (prob * t).sum((1, 2))
    den = (prob + t).sum((1, 2))
    dice = torch.where(den > 0, num / den.clamp_min(torch.finfo(prob.dtype).eps), torch.ones_like(den))
    return _reduce(1 - dice, reduction)


def bce_loss(prob: Float[Tensor, "b h w"], target: Float[Tensor, "b h w"], *, fp_weight: float = 1.0,
             reduction: Reduction = "mean") -> Tensor:
    """BCE inside the target (mean over its pixels) + ``fp_weight`` × BCE outside it (false positives)."""
    _check_seg(prob, target, "bce_loss")
    t = (target > 0.5).to(prob.dtype)
    p = prob.clamp(_LOG_EPS, 1 - _LOG_EPS)
    inside = -(torch.log(p) * t).sum((1, 2)) / t.sum((1, 2)).clamp_min(1.0)
    outside = -(torch.log1p(-p) * (1 - t)).sum((1, 2)) / (1 - t).sum((1, 2)).clamp_min(1.0)
    return _reduce(inside + fp_weight * outside, reduction)


def class_ce_loss(probs: Float[Tensor, "b c"], target: int | Tensor, *, reduction: Reduction = "mean") -> Tensor:
    """Cross-entropy toward ``target`` (a class index, or (B,) indices) from probabilities (B, C)."""
    if probs.ndim != 2:
        raise ValueError(f"class_ce_loss: probs must be (B, C), got shape {tuple(probs.shape)}")
    tgt = torch.as_tensor(target, device=probs.device, dtype=torch.long).expand(probs.shape[0])
    if int(tgt.min()) < 0 or int(tgt.max()) >= probs.shape[1]:
        raise ValueError(f"class_ce_loss: target class {target} outside 0..{probs.shape[1] - 1}")
    p = probs.gather(1, tgt[:, None])[:, 0].clamp_min(_LOG_EPS)
    return _reduce(-torch.log(p), reduction)


def task_loss(kind: LossKind, output: Tensor, target: Tensor | int, *, reduction: Reduction = "mean", **kwargs) -> Tensor:
    """Dispatch to the loss named ``kind`` (``"miss" | "soft_iou" | "dice" | "bce" | "ce"``).

    ``kwargs`` go to the loss (``n_pixels``/``generator`` for miss, ``fp_weight`` for bce).
    """
    if kind not in get_args(LossKind):
        raise ValueError(f"task_loss: unknown kind {kind!r}; use one of {get_args(LossKind)}")
    if kind == "miss":
        return miss_loss(output, target, reduction=reduction, **kwargs)  # type: ignore[arg-type]
    if kind == "soft_iou":
        return soft_iou_loss(output, target, reduction=reduction, **kwargs)  # type: ignore[arg-type]
    if kind == "dice":
        return dice_loss(output, target, reduction=reduction, **kwargs)  # type: ignore[arg-type]
    if kind == "bce":
        return bce_loss(output, target, reduction=reduction, **kwargs)  # type: ignore[arg-type]
    if kind == "ce":
        return class_ce_loss(output, target, reduction=reduction, **kwargs)
    assert_never(kind)
