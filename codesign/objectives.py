"""Task losses on an estimator's output: the quantity the co-design lowers so the frozen model succeeds.

Segmentation losses take ``prob`` (B, H, W) in [0, 1] (the estimator's target-channel probability) and a
``target`` mask (B, H, W) in {0, 1} (the object's ground-truth mask in the frame); classification takes
``probs`` (B, C) and a target class. All return a scalar (mean over the batch) or, with
``reduction="none"``, one value per image (B,). Differentiable in ``prob``.

* :func:`miss_loss` — seed 001 eq. 2: ``L = 1/N Σ_i (1 − Ẑ_i)`` over the target's pixels i (all of them, or
  ``n_pixels`` drawn uniformly at random per image, as the paper samples N = 12000 rays from the mask).
* :func:`soft_iou_loss` — ``1 − Σ p t / Σ (p + t − p t)``; :func:`dice_loss` — ``1 − 2 Σ p t / (Σ p + Σ t)``.
* :func:`bce_loss` — binary cross-entropy inside the target plus ``fp_weight`` × BCE outside it (false
  positives), each averaged over its own pixels (or, inside, over each part's pixels and then the parts).
* :func:`class_ce_loss` — ``−log p_target``.
* :func:`detection_loss` — detection: ``−log P(some box finds the object)``, the noisy-or over boxes of the
  target-class score times a soft IoU weight against the object's true box (from the frame's mask).
* :func:`task_loss` — dispatch by name; takes an estimator's :class:`~codesign.adapters.preprocessing.TaskOutput`
  or plain probabilities.

Logarithms come from the estimator's logits where it has them (``TaskOutput.logp`` / ``log1mp``: log-sigmoid,
log-softmax), so a model that is confidently wrong (p ≈ 1e-15) still gives a gradient that raises p. Given
only probabilities, ``log p`` is clamped at float32's smallest normal (1e-38), not at 1e-7: a clamp at 1e-7
has zero gradient below it, exactly where co-design is needed.
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor
from typing_extensions import assert_never

from codesign.adapters.preprocessing import TaskOutput, safe_log

__all__ = ["LossKind", "TASK_LOSSES", "default_loss", "miss_loss", "soft_iou_loss", "dice_loss", "bce_loss",
           "class_ce_loss", "detection_loss", "part_labels", "boxes_from_masks", "box_iou", "task_loss"]

LossKind = Literal["miss", "soft_iou", "dice", "bce", "ce", "det"]
Reduction = Literal["mean", "none"]

TASK_LOSSES: dict[str, tuple[str, ...]] = {
    "segmentation": ("miss", "soft_iou", "dice", "bce"),
    "classification": ("ce",),
    "detection": ("det",),
}
"""The losses each task accepts (the first of each is :func:`default_loss`'s choice, except segmentation's bce)."""


def default_loss(task: str) -> str:
    """The task loss used when a scene does not name one: bce (segmentation), ce, det."""
    return {"segmentation": "bce", "classification": "ce", "detection": "det"}[task]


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


def _log1m_prob(p: Tensor) -> Tensor:
    """``log(1 - p)`` from probabilities, finite at p = 1."""
    return torch.log1p(-p.clamp(max=1.0 - torch.finfo(p.dtype).eps / 2))


def part_labels(target: Float[Tensor, "b h w"]) -> Int[Tensor, "b h w"]:
    """Each target pixel's part (1, 2, ...: the words of a text target, as
    :func:`codesign.metrics.target_part_masks` splits them; 0 elsewhere and on dropped specks)."""
    from codesign.metrics import target_part_masks

    out = torch.zeros(target.shape, dtype=torch.long)
    for b in range(target.shape[0]):
        ys, xs = torch.nonzero(target[b] > 0.5, as_tuple=True)
        if ys.numel() == 0:
            continue
        # Split only the target's box (padded past the parts' 2 px joining): a step's labels cost the words' pixels.
        y0, x0 = max(int(ys.min()) - 4, 0), max(int(xs.min()) - 4, 0)
        box = (slice(y0, int(ys.max()) + 5), slice(x0, int(xs.max()) + 5))
        for k, m in enumerate(target_part_masks(target[b][box]), start=1):
            out[b][box][torch.from_numpy(m)] = k
    return out.to(target.device)


def bce_loss(output: Float[Tensor, "b h w"] | TaskOutput, target: Float[Tensor, "b h w"], *, fp_weight: float = 1.0,
             reduction: Reduction = "mean", parts: Int[Tensor, "b h w"] | None = None,
             part_softmax: float = 0.0) -> Tensor:
    """BCE inside the target (mean over its pixels) + ``fp_weight`` × BCE outside it (false positives).

    ``output``: the probabilities (B, H, W), or a segmentation estimator's :class:`TaskOutput`, whose ``logp`` /
    ``log1mp`` (``log p``, ``log(1 − p)`` from the logits) are then used where given (module doc), and whose
    ``valid`` (B, H, W) bool, where given, marks the pixels the model read (an estimator read on a crop): the
    false-positive term averages over those outside the target, so its weight does not shrink with the frame's area.
    ``parts`` (B, H, W) labels (:func:`part_labels`): the inside term is then the mean over each image's parts
    of the mean over each part's pixels, so a small word weighs as much as a large one (a text target
    succeeds only when every word is found). ``part_softmax`` τ > 0 then replaces that mean by the soft maximum
    ``τ·log mean_k exp(L_k / τ)`` (in nats), which leans toward the worst-found part.
    """
    if isinstance(output, TaskOutput):
        prob, logp, log1mp, valid = output.prob, output.logp, output.log1mp, output.valid
    else:
        prob, logp, log1mp, valid = output, None, None, None
    _check_seg(prob, target, "bce_loss")
    t = (target > 0.5).to(prob.dtype)
    lp = safe_log(prob) if logp is None else logp
    l1 = _log1m_prob(prob) if log1mp is None else log1mp
    if parts is None:
        inside = -(lp * t).sum((1, 2)) / t.sum((1, 2)).clamp_min(1.0)
    else:
        if parts.shape != prob.shape:
            raise ValueError(f"bce_loss: parts must match prob's shape {tuple(prob.shape)}, got {tuple(parts.shape)}")
        lab = parts.flatten(1).long()
        k = int(lab.max()) + 1 if lab.numel() else 1
        sums = torch.zeros(lab.shape[0], k, dtype=prob.dtype, device=prob.device).scatter_add(1, lab, -lp.flatten(1))
        counts = torch.zeros_like(sums).scatter_add(1, lab, torch.ones_like(lp.flatten(1)))
        sums, counts = sums[:, 1:], counts[:, 1:]
        present = counts > 0
        per_part = sums / counts.clamp_min(1.0)
        if part_softmax > 0:  # τ·log mean_k exp(L_k / τ): between the mean (τ → ∞) and the worst part (τ → 0)
            z = torch.where(present, per_part / part_softmax, torch.full_like(per_part, torch.finfo(prob.dtype).min))
            n = present.sum(1)
            inside = part_softmax * (torch.logsumexp(z, 1) - torch.log(n.clamp_min(1).to(prob.dtype)))
            inside = torch.where(n > 0, inside, torch.zeros_like(inside))
        else:
            present = present.to(prob.dtype)
            inside = (per_part * present).sum(1) / present.sum(1).clamp_min(1.0)
    out_w = 1 - t if valid is None else (1 - t) * valid.to(prob.dtype)
    outside = -(l1 * out_w).sum((1, 2)) / out_w.sum((1, 2)).clamp_min(1.0)
    return _reduce(inside + fp_weight * outside, reduction)


def class_ce_loss(probs: Float[Tensor, "b c"], target: int | Tensor, *, reduction: Reduction = "mean",
                  logp: Tensor | None = None) -> Tensor:
    """Cross-entropy toward ``target`` (a class index, or (B,) indices) from probabilities (B, C), or from
    log-probabilities ``logp`` (B, C) where given."""
    if probs.ndim != 2:
        raise ValueError(f"class_ce_loss: probs must be (B, C), got shape {tuple(probs.shape)}")
    tgt = torch.as_tensor(target, device=probs.device, dtype=torch.long).expand(probs.shape[0])
    if int(tgt.min()) < 0 or int(tgt.max()) >= probs.shape[1]:
        raise ValueError(f"class_ce_loss: target class {target} outside 0..{probs.shape[1] - 1}")
    lp = safe_log(probs) if logp is None else logp
    return _reduce(-lp.gather(1, tgt[:, None])[:, 0], reduction)


def boxes_from_masks(masks: Float[Tensor, "b h w"], min_size: float = 0.0) -> tuple[Tensor, Tensor]:
    """Tight xyxy pixel boxes (B, 4) of ``masks > 0.5`` and which are valid (B,): non-empty, both sides >= ``min_size``.

    Pixel (i, j) covers [j, j + 1) x [i, i + 1): a one-pixel mask gives a 1 x 1 box.
    """
    m = masks > 0.5
    rows, cols = m.any(2), m.any(1)
    b = masks.shape[0]
    boxes = torch.zeros(b, 4, dtype=torch.float32, device=masks.device)
    valid = rows.any(1)
    for i in range(b):
        if valid[i]:
            ys, xs = torch.nonzero(rows[i])[:, 0], torch.nonzero(cols[i])[:, 0]
            boxes[i] = torch.tensor([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=torch.float32)
    size_ok = ((boxes[:, 2] - boxes[:, 0]) >= min_size) & ((boxes[:, 3] - boxes[:, 1]) >= min_size)
    return boxes, valid & size_ok


def box_iou(boxes: Float[Tensor, "b n 4"], gt: Float[Tensor, "b 4"]) -> Tensor:
    """IoU (B, N) of each xyxy box with its image's box; differentiable, 0 for degenerate or disjoint boxes.

    Boxes with x2 < x1 (or y2 < y1) count as empty.
    """
    x1 = torch.maximum(boxes[..., 0], gt[:, None, 0])
    y1 = torch.maximum(boxes[..., 1], gt[:, None, 1])
    x2 = torch.minimum(boxes[..., 2], gt[:, None, 2])
    y2 = torch.minimum(boxes[..., 3], gt[:, None, 3])
    inter = (x2 - x1).clamp_min(0) * (y2 - y1).clamp_min(0)
    area = (boxes[..., 2] - boxes[..., 0]).clamp_min(0) * (boxes[..., 3] - boxes[..., 1]).clamp_min(0)
    area_gt = ((gt[:, 2] - gt[:, 0]).clamp_min(0) * (gt[:, 3] - gt[:, 1]).clamp_min(0))[:, None]
    union = area + area_gt - inter
    return torch.where(union > 0, inter / union.clamp_min(1e-12), torch.zeros_like(union))


def detection_loss(out: TaskOutput, target: Float[Tensor, "b h w"], *, iou_at: float = 0.5, softness: float = 0.1,
                   reduction: Reduction = "mean") -> Tensor:
    """``−log P(some box finds the object)`` per image (module doc).

    Box i finds the object with probability ``q_i = p_i · w(IoU_i)``: its target-class score times a soft step
    at the IoU the success criterion asks (``iou_at`` = 0.5), ``w(u) ∝ σ((u − iou_at) / softness) − σ(−iou_at /
    softness)``, scaled to w(1) = 1. The step is soft, so while no box overlaps the true box enough yet the
    best-placed boxes still get a gradient, on their score and their coordinates (w(0.3) ≈ 0.11); and it is 0
    at IoU 0, so a confident box elsewhere in the image (another object) neither counts nor drowns the
    gradient of the boxes on the object. The boxes' events are combined by a noisy-or, ``1 − Π (1 − q_i)``,
    computed in log space: finite for no boxes (loss = −log of float32's smallest normal, ≈ 87), all-zero
    scores, boxes outside the image and zero-area boxes. An image without a valid true box (empty mask)
    contributes 0.
    """
    if out.boxes is None:
        raise ValueError("detection_loss needs a detector's output (boxes and scores); check the card's task")
    boxes, logp = out.boxes, out.logp
    gt, valid = boxes_from_masks(target)
    gt = gt.to(boxes)
    if boxes.shape[1] == 0:
        per = torch.full((boxes.shape[0],), -math.log(torch.finfo(torch.float32).tiny), dtype=boxes.dtype,
                         device=boxes.device) + 0.0 * logp.sum()
        return _reduce(torch.where(valid, per, torch.zeros_like(per)), reduction)
    iou = box_iou(boxes, gt)
    lo, hi = torch.sigmoid(torch.tensor(-iou_at / softness)), torch.sigmoid(torch.tensor((1 - iou_at) / softness))
    w = (torch.sigmoid((iou - iou_at) / softness) - lo) / (hi - lo)
    lq = logp + safe_log(w.clamp(0.0, 1.0))  # log q_i
    lq = lq.clamp(max=math.log1p(-1e-6))  # q < 1: log1p(-q) stays finite
    s = torch.log1p(-torch.exp(lq)).sum(1)  # log Π (1 − q_i)
    lse = torch.logsumexp(lq, 1)  # log Σ q_i: P(some box) when every q_i is tiny
    tiny = math.log(torch.finfo(torch.float32).tiny)
    log_p_any = torch.where(lse < -10.0, lse, torch.log(-torch.expm1(s.clamp(max=-1e-30))))
    per = -log_p_any.clamp_min(tiny)
    return _reduce(torch.where(valid, per, torch.zeros_like(per)), reduction)


def task_loss(kind: LossKind | Literal["auto"], output: Tensor | TaskOutput, target: Tensor | int, *, reduction: Reduction = "mean",
              **kwargs) -> Tensor:
    """Dispatch to the loss named ``kind`` (``"miss" | "soft_iou" | "dice" | "bce" | "ce" | "det"``, or ``"auto"``:
    the output's task's default, :func:`default_loss`).

    ``output`` is an estimator's :class:`TaskOutput` (losses then use its log-probabilities) or plain
    probabilities. ``kwargs`` go to the loss (``n_pixels``/``generator`` for miss, ``fp_weight`` for bce).
    """
    if kind == "auto":  # the config's default: the output's task decides
        task = output.task if isinstance(output, TaskOutput) else ("classification" if output.ndim == 2 else "segmentation")
        kind = default_loss(task)  # type: ignore[assignment]
    if kind not in get_args(LossKind):
        raise ValueError(f"task_loss: unknown kind {kind!r}; use one of {get_args(LossKind)} or 'auto'")
    if isinstance(output, TaskOutput):
        if kind not in TASK_LOSSES[output.task]:
            raise ValueError(f"task_loss: loss {kind!r} does not apply to {output.task}; use one of {TASK_LOSSES[output.task]}")
        if kind == "det":
            return detection_loss(output, target, reduction=reduction, **kwargs)  # type: ignore[arg-type]
        if kind == "bce":
            return bce_loss(output, target, reduction=reduction, **kwargs)  # type: ignore[arg-type]
        if kind == "ce":
            return class_ce_loss(output.prob, target, reduction=reduction, logp=output.logp, **kwargs)
        output = output.prob
    elif kind == "det":
        raise ValueError("task_loss: 'det' needs the detector's TaskOutput (boxes and scores), not probabilities")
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
