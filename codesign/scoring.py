"""Scoring: how the frozen estimator does on held-out frames, and how large the change is.

* :func:`render_composites` renders a field into frames (uncached) and composites it over their photos;
  :func:`heldout_scores` renders and scores in one go (before: the base field; after: the perturbed one);
* :func:`score_frames`: per-frame success, IoU and soft score (:func:`codesign.metrics.task_scores`) and a
  picture of the estimator's output; :func:`paired_score` is what the Wilcoxon test (:func:`wilcoxon`) pairs;
* :func:`change_size`: ΔE2000 and RGB L2 of the change on the object's pixels;
* :func:`save_images`: composites and output pictures into a run folder's ``images/``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from codesign.data.types import Frame
from codesign.errors import InputError
from codesign.io import encode_png
from codesign.runfolder import RunFolder

__all__ = [
    "render_composites",
    "score_frames",
    "paired_score",
    "change_size",
    "wilcoxon",
    "frames_tensors",
    "targets",
    "heldout_scores",
    "save_images",
]


@torch.no_grad()
def render_composites(field_fn, frames: list[Frame], aabb: Tensor, rkw: dict, mode: str = "opacity") -> list:
    """Full (uncached) renders of the object into each frame: :class:`~codesign.render.composite.FrameRender` list."""
    from codesign.render.composite import render_frame

    return [render_frame(field_fn, f, aabb=aabb, renderer_kwargs=rkw, mode=mode) for f in frames]


@torch.no_grad()
def score_frames(estimator, images: Tensor, masks: Tensor, batch: int = 8,
                 silhouettes: Tensor | None = None) -> dict[str, np.ndarray]:
    """Per-frame ``success``, ``iou`` and ``mean_prob`` (:func:`codesign.metrics.task_scores`) of the estimator
    on composites (N, H, W, 3) against ``masks`` (what it should find), and ``prob``: an (N, H, W) picture of its
    outputs. ``silhouettes`` (N, H, W; default ``masks``) locate the object for estimators that crop around it."""
    from codesign.metrics import output_image, task_scores
    from codesign.objectives import boxes_from_masks

    rows: dict[str, list] = {"success": [], "iou": [], "mean_prob": [], "prob": []}
    h, w = images.shape[1:3]
    for i in range(0, images.shape[0], batch):
        x = images[i : i + batch].permute(0, 3, 1, 2).float()
        if getattr(estimator, "crops", False):
            sil = (masks if silhouettes is None else silhouettes)[i : i + batch]
            out = estimator.predict(x, boxes=boxes_from_masks(sil.float())[0])
        elif hasattr(estimator, "predict"):
            out = estimator.predict(x)
        else:  # a plain callable: (B, 3, H, W) images -> (B, H, W) probabilities
            from codesign.adapters.preprocessing import TaskOutput, safe_log

            p = estimator(x)
            out = TaskOutput("segmentation", p, safe_log(p))
        sc = task_scores(out, masks[i : i + batch].to(out.prob.device, torch.float32))
        for k in ("success", "iou", "mean_prob"):
            rows[k].append(sc[k].cpu())
        rows["prob"].append(torch.stack([output_image(out, j, h, w).cpu() for j in range(x.shape[0])]))
    res = {k: torch.cat(v).numpy() for k, v in rows.items() if k != "prob"}
    res["prob"] = torch.cat(rows["prob"])
    return res


def paired_score(scores: dict[str, np.ndarray], task: str) -> np.ndarray:
    """The per-frame score the Wilcoxon test pairs: IoU (segmentation, detection) or target probability."""
    return scores["mean_prob"] if task == "classification" else scores["iou"]


def wilcoxon(after: np.ndarray, before: np.ndarray) -> float | None:
    """Paired Wilcoxon signed-rank p-value of per-frame scores; None when there is nothing to test."""
    from scipy.stats import wilcoxon as _wilcoxon

    d = after - before
    if len(d) < 2 or np.allclose(d, 0):
        return None
    return float(_wilcoxon(after, before).pvalue)


@torch.no_grad()
def change_size(before: Tensor, after: Tensor, masks: Tensor) -> dict[str, float]:
    """Size of the change on object pixels (N, H, W, 3 composites; masks N, H, W): ΔE2000 and RGB L2."""
    from codesign.colour import delta_e2000_rgb

    sel = masks > 0.5
    if not bool(sel.any()):
        raise InputError("no object pixels in the held-out frames' masks; cannot measure the change")
    de = delta_e2000_rgb(before.double(), after.double())[sel].float()
    l2 = (after - before).norm(dim=-1)[sel]
    q = torch.quantile(de, torch.tensor([0.5, 0.95]))
    return {
        "change.delta_e2000.mean": float(de.mean()), "change.delta_e2000.median": float(q[0]),
        "change.delta_e2000.p95": float(q[1]), "change.delta_e2000.max": float(de.max()),
        "change.delta_e2000.share_above_2_3": float((de > 2.3).float().mean()),
        "change.rgb_l2.mean": float(l2.mean()),
    }


def frames_tensors(frames: list[Frame]) -> tuple[Tensor, Tensor]:
    """(backgrounds (N, H, W, 3), object silhouettes (N, H, W)): where the change is measured."""
    return torch.stack([f.background for f in frames]), torch.stack([f.mask for f in frames])


def targets(frames: list[Frame]) -> Tensor:
    """(N, H, W) what the estimator should find in each frame (its target region, else the silhouette)."""
    return torch.stack([f.task_target for f in frames])


def heldout_scores(scene, base, aabb: Tensor, frames: list[Frame], estimator, field_fn=None) -> tuple[Tensor, dict]:
    """Render (uncached) the object with ``field_fn`` (default: the base field of ``base``, a
    :class:`~codesign.base_field.BaseModel`) into held-out frames and score: (composites, :func:`score_frames`)."""
    mode = scene.cfg.optimize.composite
    renders = render_composites(field_fn or base.field, frames, aabb, base.renderer_kwargs(), mode)
    images = torch.stack([r.image for r in renders])
    return images, score_frames(estimator, images, targets(frames), silhouettes=frames_tensors(frames)[1])


def save_images(run: RunFolder, tag: str, frames: list[Frame], images: Tensor, probs: Tensor) -> None:
    """``images/heldout_NN_TAG.png`` (the composites) and ``images/heldout_NN_prob_TAG.png`` (the outputs)."""
    from codesign.io import atomic_write_bytes

    for i, f in enumerate(frames):
        name = f"{i:02d}"
        atomic_write_bytes(run.file(f"images/heldout_{name}_{tag}.png"), encode_png(images[i]))
        p = probs[i][..., None].expand(*probs[i].shape, 3)
        atomic_write_bytes(run.file(f"images/heldout_{name}_prob_{tag}.png"), encode_png(p))
