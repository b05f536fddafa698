"""Estimators that read a crop around the object (``[input] crop = "object"``), as unadversarial examples feed a
classifier, or as an expensive fully convolutional model is run on the object's neighbourhood only.

For each image a square window around the object's box (``crop_scale`` × its longer side, at least 8 px) is
resampled differentiably (:func:`torchvision.ops.roi_align`, area-averaging when it shrinks; zeros outside the
image) to the network's input: the card's ``size``, or for ``multiple_of`` cards the window's own pixel size
rounded to the multiple (the frame's scale, so a fully convolutional model sees the object as in the frame).
The outputs are mapped back to the whole image: segmentation maps are resampled into the window (probability
0 outside it), detection boxes are moved and scaled into the image's pixels, class probabilities stay.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from codesign.adapters.preprocessing import TaskOutput, safe_log

__all__ = ["crop_windows", "predict_on_crops"]

_MIN_SIDE = 8.0


def crop_windows(boxes: Tensor, scale: float) -> Tensor:
    """(B, 4) xyxy object boxes → (B, 4) square xyxy windows of side ``scale`` × the longer side, same centre."""
    c = (boxes[:, :2] + boxes[:, 2:]) / 2
    side = ((boxes[:, 2:] - boxes[:, :2]).amax(1) * scale).clamp_min(_MIN_SIDE)[:, None]
    return torch.cat([c - side / 2, c + side / 2], 1)


def _window_grid(windows: Tensor, height: int, width: int, dtype) -> Tensor:
    """(B, H, W, 2) grid_sample coordinates of each image pixel's centre in its window ([-1, 1] inside)."""
    u = (torch.arange(width, dtype=dtype, device=windows.device) + 0.5)[None, :]
    v = (torch.arange(height, dtype=dtype, device=windows.device) + 0.5)[None, :]
    x0, y0, x1, y1 = (windows[:, k : k + 1].to(dtype) for k in range(4))
    gx = (u - x0) / (x1 - x0) * 2 - 1  # (B, W)
    gy = (v - y0) / (y1 - y0) * 2 - 1  # (B, H)
    return torch.stack(torch.broadcast_tensors(gx[:, None, :], gy[:, :, None]), -1)


def _paste(maps: Tensor, windows: Tensor, height: int, width: int, outside: float) -> Tensor:
    """(B, h, w) maps over the windows → (B, H, W) over the images (bilinear), ``outside`` beyond the windows."""
    grid = _window_grid(windows.to(maps.device), height, width, maps.dtype)  # (B, H, W, 2)
    out = F.grid_sample(maps[:, None], grid, mode="bilinear", padding_mode="border", align_corners=False)[:, 0]
    inside = (grid.abs() <= 1).all(-1)
    return torch.where(inside, out, torch.full_like(out, outside))


def predict_on_crops(est, images: Tensor, boxes: Tensor, scale: float | None = None) -> TaskOutput:
    """The estimator's :class:`TaskOutput` for ``images`` (B, 3, H, W), read on crops around ``boxes`` (B, 4);
    ``scale`` overrides the card's ``crop_scale`` (co-design's ``optimize.crop_scale``)."""
    from torchvision.ops import roi_align

    spec = est.card.input
    b, _, height, width = images.shape
    boxes = torch.as_tensor(boxes, dtype=images.dtype, device=images.device).reshape(-1, 4)
    if boxes.shape[0] != b or not bool(torch.isfinite(boxes).all()):
        raise ValueError(f"estimator {est.card.label}: input.crop = 'object' needs one finite xyxy box per image, got "
                         f"{tuple(boxes.shape)}")
    windows = crop_windows(boxes, spec.crop_scale if scale is None else scale)
    if spec.size is not None:
        ch, cw = spec.size[1], spec.size[0]
    else:
        m = spec.multiple_of
        side = float((windows[:, 2] - windows[:, 0]).max())
        ch = cw = max(m, int(math.ceil(side / m)) * m)
    crops = roi_align(images, [w[None] for w in windows], output_size=(ch, cw), spatial_scale=1.0,
                      sampling_ratio=-1, aligned=True)
    out = est._predict(crops)
    if out.task == "classification":
        return out
    if out.task == "detection":
        scale = torch.stack([(windows[:, 2] - windows[:, 0]) / cw, (windows[:, 3] - windows[:, 1]) / ch], 1).repeat(1, 2)
        shift = windows[:, :2].repeat(1, 2)
        return TaskOutput("detection", out.prob, out.logp, out.log1mp, boxes=out.boxes * scale[:, None] + shift[:, None],
                          threshold=out.threshold, target=out.target)
    tiny = float(safe_log(torch.zeros(())))
    prob = _paste(out.prob, windows, height, width, 0.0)
    logp = _paste(out.logp, windows, height, width, tiny)
    log1mp = _paste(out.log1mp, windows, height, width, 0.0) if out.log1mp is not None else None
    valid = (_window_grid(windows, height, width, prob.dtype).abs() <= 1).all(-1)
    return TaskOutput("segmentation", prob, logp, log1mp, target=out.target, regions=out.regions, valid=valid)
