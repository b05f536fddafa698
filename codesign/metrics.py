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

Segmentation cards with ``[output] regions = "db"`` (text detectors that mark a shrunk kernel of each line)
are scored per word, box against box as text detection is scored (ICDAR's IoU ≥ 0.5): the map's regions become
boxes as DB's post-process makes them (:func:`db_regions`: pixels above ``region_threshold``, regions whose mean
probability reaches ``box_threshold``, each box grown by DB's unclip); each part of the target (each word's
kernel, :func:`target_part_masks`) becomes its box grown by the same unclip (:func:`word_boxes`); a word is
found when some region box overlaps its box by IoU ≥ 0.5. ``success`` is 1 when every word is found (a region
merged over two words overlaps neither by 0.5), ``iou`` is the mean over words of the best box IoU and
``mean_prob`` the share of words found (the recall).
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

__all__ = ["iou", "mean_prob_inside", "accuracy", "top1", "task_scores", "SUCCESS_IOU", "output_image", "db_regions", "word_boxes",
           "target_part_masks"]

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

    if out.task == "segmentation" and out.regions is not None:
        return _region_scores(out, masks)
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


def db_regions(prob: Tensor, spec) -> Tensor:
    """(N, 4) xyxy boxes of one (H, W) probability map, as DB's post-process finds text regions.

    Pixels above ``spec.region_threshold`` form 8-connected regions (:func:`scipy.ndimage.label`); a region is
    kept when its mean probability reaches ``spec.box_threshold``; its bounding box grows on every side by
    ``area × unclip / perimeter`` of that box (DB's unclip of the shrunk kernel).
    """
    import numpy as np
    from scipy import ndimage

    p = prob.detach().float().cpu().numpy()
    lab, n = ndimage.label(p > spec.region_threshold, structure=np.ones((3, 3)))
    boxes = []
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        if sl is None:
            continue
        region = lab[sl] == k
        if float(p[sl][region].mean()) < spec.box_threshold:
            continue
        y0, y1, x0, x1 = sl[0].start, sl[0].stop, sl[1].start, sl[1].stop
        w, h = x1 - x0, y1 - y0
        d = w * h * spec.unclip / (2.0 * (w + h))
        boxes.append([x0 - d, y0 - d, x1 + d, y1 + d])
    return torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4)


def word_boxes(mask: Tensor, unclip: float) -> Tensor:
    """(N, 4) xyxy boxes of the words of a (H, W) text target: each part's tight box (:func:`target_part_masks`)
    grown on every side by ``area × unclip / perimeter``, as :func:`db_regions` grows a detected kernel."""
    import numpy as np

    boxes = []
    for part in target_part_masks(mask):
        ys, xs = np.nonzero(part)
        x0, y0, x1, y1 = float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)
        d = (x1 - x0) * (y1 - y0) * unclip / (2.0 * ((x1 - x0) + (y1 - y0)))
        boxes.append([x0 - d, y0 - d, x1 + d, y1 + d])
    return torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4)


def _region_scores(out, masks: Tensor) -> dict[str, Tensor]:
    from codesign.objectives import box_iou

    spec = out.regions
    success, recall, mean_iou = [], [], []
    for i in range(out.prob.shape[0]):
        words = word_boxes(masks[i], spec.unclip)
        if words.shape[0] == 0:
            success.append(0.0), recall.append(0.0), mean_iou.append(0.0)
            continue
        found = db_regions(out.prob[i], spec)
        best = box_iou(found[None].expand(words.shape[0], -1, -1), words).amax(1) if found.shape[0] else torch.zeros(words.shape[0])
        hit = best >= SUCCESS_IOU
        success.append(float(hit.all())), recall.append(float(hit.float().mean())), mean_iou.append(float(best.mean()))
    t = lambda v: torch.tensor(v, dtype=torch.float32)  # noqa: E731
    return {"success": t(success), "mean_prob": t(recall), "iou": t(mean_iou)}


def target_part_masks(mask: Tensor, min_share: float = 0.1, join_px: int = 2) -> list:
    """The parts of a (H, W) target mask (each word of a text target) as boolean numpy masks.

    Pixels closer than ``join_px`` join one part (a word's letters, broken when it was resampled into the
    frame); parts smaller than ``min_share`` of the largest are dropped (specks of a word's ornaments).
    """
    import numpy as np
    from scipy import ndimage

    m = mask.detach().float().cpu().numpy() > 0.5
    joined = ndimage.binary_dilation(m, iterations=join_px) if join_px > 0 else m
    lab, n = ndimage.label(joined, structure=np.ones((3, 3)))
    lab = np.where(m, lab, 0)
    sizes = [int((lab == k).sum()) for k in range(1, n + 1)]
    if not sizes or max(sizes) == 0:
        return []
    return [lab == k for k, a in zip(range(1, n + 1), sizes) if a > 0 and a >= min_share * max(sizes)]
