"""Differentiable input and output conversions between codesign images and a network's tensors.

Input: float images (B, 3, H, W) sRGB in [0, 1] → resize → channel order → value range → mean/std → layout.
Output: the selected raw tensor(s) → a :class:`TaskOutput`: probabilities *and* their logarithms, computed
from the logits (log-sigmoid / log-softmax), so a task loss keeps its gradient where the model is confidently
wrong (p ≈ 1e-15, far below any clamp a loss could put on a probability). Segmentation: layout to
channels-first → resize back to (H, W) → activation → channel. Detection: boxes to xyxy pixels of the image
the estimator was given, scores of the target class.

Every step is plain torch, so gradients flow from the task output back to the image. Resizing is bilinear
(antialiased when shrinking, which torch differentiates too); segmentation scores are resized *before* the
activation so the returned probabilities stay in [0, 1] and softmax stays normalised.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor
from typing_extensions import assert_never

from codesign.adapters.card import EstimatorCard, InputSpec, OutputSpec

__all__ = ["network_size", "resize_images", "preprocess", "select_output", "postprocess", "TaskOutput", "safe_log", "boxes_to_xyxy"]

# The smallest normal float32: log() of a probability is clamped only here, where float32 itself stops
# resolving it; a clamp at 1e-7 (as losses used to) cuts the gradient off for a model that is confidently wrong.
_TINY = float(torch.finfo(torch.float32).tiny)


def safe_log(p: Tensor) -> Tensor:
    """``log(p)`` for probabilities, finite at p = 0, with its gradient intact down to float32's smallest normal."""
    return torch.log(p.clamp_min(_TINY))


@dataclass
class TaskOutput:
    """What an estimator says about a batch, in the task's own terms.

    * segmentation: ``prob``, ``logp``, ``log1mp`` (B, H, W): target-channel probability per pixel and
      ``log p``, ``log(1 - p)``;
    * classification: ``prob``, ``logp`` (B, C) over classes (``log1mp`` None);
    * detection: ``boxes`` (B, N, 4) xyxy in pixels of the image the estimator was given, ``prob``, ``logp``,
      ``log1mp`` (B, N) the target-class score of each box; ``threshold`` is the card's detection threshold.
    """

    task: str
    prob: Tensor
    logp: Tensor
    log1mp: Tensor | None = None
    boxes: Tensor | None = None
    threshold: float = 0.5
    target: int = 0
    regions: Any = None
    """Segmentation cards scored as region boxes: the card's :class:`~codesign.adapters.card.RegionSpec`."""
    valid: Tensor | None = None
    """Segmentation read on crops (:func:`~codesign.adapters.crop.predict_on_crops`): (B, H, W) bool, the pixels
    the model actually read; the maps are filled with p = 0 beyond them, and losses average only over them."""



def network_size(spec: InputSpec, height: int, width: int) -> tuple[int, int]:
    """(h, w) of the network input for an image of ``height x width``."""
    if spec.size is not None:
        return spec.size[1], spec.size[0]
    m = spec.multiple_of
    assert m is not None
    return max(m, round(height / m) * m), max(m, round(width / m) * m)


def resize_images(x: Tensor, hw: tuple[int, int]) -> Tensor:
    """Bilinear resize of (B, C, h, w); antialiased when shrinking."""
    if tuple(x.shape[-2:]) == tuple(hw):
        return x
    shrink = hw[0] < x.shape[-2] or hw[1] < x.shape[-1]
    return F.interpolate(x, size=hw, mode="bilinear", align_corners=False, antialias=shrink)


def preprocess(images: Float[Tensor, "b 3 h w"], spec: InputSpec) -> Tensor:
    """Map sRGB [0, 1] images (B, 3, H, W) to the network's input (B, 3, h, w) or (B, h, w, 3)."""
    x = resize_images(images, network_size(spec, images.shape[-2], images.shape[-1]))
    if spec.channels == "BGR":
        x = x.flip(1)
    elif spec.channels != "RGB":
        assert_never(spec.channels)
    lo, hi = spec.range
    if (lo, hi) != (0.0, 1.0):
        x = x * (hi - lo) + lo
    if spec.mean != (0.0, 0.0, 0.0) or spec.std != (1.0, 1.0, 1.0):
        mean = torch.tensor(spec.mean, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(spec.std, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        x = (x - mean) / std
    if spec.layout == "NHWC":
        x = x.permute(0, 2, 3, 1)
    elif spec.layout != "NCHW":
        assert_never(spec.layout)
    return x.contiguous()


def _pick(outputs: Any, index: int | None, name: str | None, card: EstimatorCard, names: Sequence[str],
          what: str = "output") -> Tensor:
    if isinstance(outputs, Tensor):
        seq, keys = [outputs], list(names[:1])
    elif isinstance(outputs, Mapping):
        keys, seq = list(outputs.keys()), list(outputs.values())
    elif isinstance(outputs, (tuple, list)):
        seq, keys = list(outputs), list(names)
    else:
        raise ValueError(f"estimator {card.label}: network returned {type(outputs).__name__}, expected tensor(s)")
    if name is not None:
        if name not in keys:
            raise ValueError(f"estimator {card.label}: {what} = {name!r} not among outputs {keys}")
        out = seq[keys.index(name)]
    else:
        assert index is not None
        if index >= len(seq):
            raise ValueError(f"estimator {card.label}: {what} = {index} but the network has {len(seq)} output(s)")
        out = seq[index]
    if not isinstance(out, Tensor):
        raise ValueError(f"estimator {card.label}: selected output is {type(out).__name__}, not a tensor")
    return out


def select_output(outputs: Any, spec: OutputSpec, card: EstimatorCard, names: Sequence[str] = ()) -> Any:
    """Pick the task's tensor from a network's outputs (tensor, tuple/list, or name → tensor mapping).

    ``names`` gives the output names of a tuple-returning network (ONNX graph outputs) for ``[output] name``.
    Detection cards get a ``(boxes, scores)`` pair.
    """
    det = spec.detection
    if det is not None:
        sel = []
        for key in ("boxes", "scores"):
            ref = getattr(det, key)
            idx, nm = (ref, None) if isinstance(ref, int) else (None, ref)
            sel.append(_pick(outputs, idx, nm, card, names, what=f"output.{key}"))
        return tuple(sel)
    what = "output.name" if spec.name is not None else "output.index"
    return _pick(outputs, spec.index, spec.name, card, names, what=what)


def _check_finite(raw: Tensor, card: EstimatorCard, what: str = "output") -> None:
    if not torch.isfinite(raw).all():
        n = int((~torch.isfinite(raw)).sum())
        raise ValueError(f"estimator {card.label}: {what} tensor {tuple(raw.shape)} has {n} NaN/inf value(s)")


def _log_probs(x: Tensor, activation: str, dim: int) -> tuple[Tensor, Tensor]:
    """(prob, log prob) of scores ``x`` under ``activation`` (``none``: x already holds probabilities)."""
    if activation == "sigmoid":
        return torch.sigmoid(x), F.logsigmoid(x)
    if activation == "softmax":
        return torch.softmax(x, dim=dim), torch.log_softmax(x, dim=dim)
    if activation == "none":
        return x, safe_log(x)
    raise ValueError(f"unknown activation {activation!r}")


def _log1m(x: Tensor, activation: str, channel: int, dim: int) -> Tensor:
    """``log(1 - p)`` of the target channel, from the scores: stable where p is near 0 or 1."""
    if activation == "sigmoid":
        return F.logsigmoid(-x.select(dim, channel))
    if activation == "softmax":
        others = x.clone() if x.shape[dim] > 1 else None
        if others is None:  # a single-class softmax is always 1
            return torch.full_like(x.select(dim, channel), -torch.inf).clamp_min(torch.finfo(x.dtype).min)
        mask = torch.zeros(x.shape[dim], dtype=torch.bool, device=x.device)
        mask[channel] = True
        shape = [1] * x.ndim
        shape[dim] = -1
        others = x.masked_fill(mask.view(shape), -torch.inf)
        return torch.logsumexp(others, dim=dim) - torch.logsumexp(x, dim=dim)
    if activation == "none":
        p = x.select(dim, channel)
        return torch.log1p(-p.clamp(max=1.0 - torch.finfo(p.dtype).eps / 2))
    raise ValueError(f"unknown activation {activation!r}")


def boxes_to_xyxy(boxes: Tensor, box_format: str) -> Tensor:
    """(..., 4) boxes in ``xyxy`` / ``xywh`` (top-left corner, size) / ``cxcywh`` (centre, size) → xyxy."""
    if box_format == "xyxy":
        return boxes
    a, b, c, d = boxes.unbind(-1)
    if box_format == "xywh":
        return torch.stack([a, b, a + c, b + d], dim=-1)
    if box_format == "cxcywh":
        return torch.stack([a - c / 2, b - d / 2, a + c / 2, b + d / 2], dim=-1)
    raise ValueError(f"unknown box format {box_format!r}")


def _detection(raw: tuple[Tensor, Tensor], card: EstimatorCard, height: int, width: int, batch: int) -> TaskOutput:
    spec = card.output
    det = spec.detection
    assert det is not None
    boxes, scores = raw
    _check_finite(boxes, card, "boxes output")
    _check_finite(scores, card, "scores output")
    if boxes.ndim != 3 or boxes.shape[-1] != 4 or boxes.shape[0] != batch:
        raise ValueError(f"estimator {card.label}: boxes output tensor has shape {tuple(boxes.shape)}, expected (B, N, 4) "
                         f"with B = {batch}; check output.boxes in the card")
    if scores.ndim == 3 and scores.shape[-1] == 1 and spec.activation != "softmax":
        scores = scores[..., 0]
    if scores.ndim not in (2, 3) or scores.shape[0] != batch or scores.shape[1] != boxes.shape[1]:
        raise ValueError(f"estimator {card.label}: scores output tensor has shape {tuple(scores.shape)}, expected (B, N, C) "
                         f"or (B, N) with N = {boxes.shape[1]} boxes; check output.scores in the card")
    if scores.ndim == 2:
        if spec.channel != 0:
            raise ValueError(f"estimator {card.label}: output.channel = {spec.channel} but the scores output has one class "
                             f"per box (shape {tuple(scores.shape)})")
        if spec.activation == "softmax":
            raise ValueError(f"estimator {card.label}: output.activation = 'softmax' needs (B, N, C) scores, got "
                             f"{tuple(scores.shape)}")
        prob, logp = _log_probs(scores, spec.activation, dim=-1)
        log1mp = _log1m(scores.unsqueeze(-1), spec.activation, 0, -1)
    else:
        if spec.channel >= scores.shape[-1]:
            raise ValueError(f"estimator {card.label}: output.channel = {spec.channel} but the model has "
                             f"{scores.shape[-1]} classes (0..{scores.shape[-1] - 1})")
        p_all, lp_all = _log_probs(scores, spec.activation, dim=-1)
        prob, logp = p_all[..., spec.channel], lp_all[..., spec.channel]
        log1mp = _log1m(scores, spec.activation, spec.channel, -1)
    h_in, w_in = network_size(card.input, height, width)
    xyxy = boxes_to_xyxy(boxes, det.box_format)
    if det.box_units == "normalized":
        sx, sy = float(width), float(height)
    else:
        sx, sy = width / w_in, height / h_in
    scale = torch.tensor([sx, sy, sx, sy], dtype=xyxy.dtype, device=xyxy.device)
    return TaskOutput("detection", prob, logp, log1mp, boxes=xyxy * scale, threshold=det.threshold, target=spec.channel)


def postprocess_task(raw: Any, card: EstimatorCard, height: int, width: int, batch: int) -> TaskOutput:
    """Selected raw output(s) → :class:`TaskOutput` (module doc).

    Raises ValueError naming the card and the tensor for a wrong rank, batch or a missing channel / class, and
    for NaN/inf values.
    """
    spec = card.output
    task = card.task
    if task == "detection":
        return _detection(raw, card, height, width, batch)
    _check_finite(raw, card)
    if raw.ndim == 0 or raw.shape[0] != batch:
        raise ValueError(f"estimator {card.label}: output tensor {tuple(raw.shape)} does not have batch size {batch} first")
    if task == "classification":
        if raw.ndim != 2:
            raise ValueError(f"estimator {card.label}: classification output tensor has shape {tuple(raw.shape)}, expected (B, C)")
        if spec.channel >= raw.shape[1]:
            raise ValueError(f"estimator {card.label}: output.channel = {spec.channel} but the output has {raw.shape[1]} classes")
        prob, logp = _log_probs(raw, spec.activation, dim=1)
        return TaskOutput("classification", prob, logp, None, target=spec.channel)
    if task == "segmentation":
        if raw.ndim == 3:  # (B, h, w): one score map
            raw = raw.unsqueeze(1)
        elif raw.ndim == 4:
            if spec.layout == "NHWC":
                raw = raw.permute(0, 3, 1, 2)
        else:
            raise ValueError(
                f"estimator {card.label}: segmentation output tensor has shape {tuple(raw.shape)}, expected (B, C, h, w) or (B, h, w)"
            )
        if spec.channel >= raw.shape[1]:
            raise ValueError(f"estimator {card.label}: output.channel = {spec.channel} but the output has {raw.shape[1]} channel(s)")
        c = spec.channel
        if spec.activation == "softmax":
            x = resize_images(raw, (height, width))
            p_all, lp_all = _log_probs(x, "softmax", dim=1)
            return TaskOutput("segmentation", p_all[:, c], lp_all[:, c], _log1m(x, "softmax", c, 1), target=c,
                              regions=spec.regions)
        x = resize_images(raw[:, c : c + 1], (height, width))
        prob, logp = _log_probs(x[:, 0], spec.activation, dim=1)
        return TaskOutput("segmentation", prob, logp, _log1m(x, spec.activation, 0, 1), target=c, regions=spec.regions)
    assert_never(task)


def postprocess(raw: Any, card: EstimatorCard, height: int, width: int, batch: int) -> Tensor:
    """Selected raw output → the task's probabilities: (B, H, W) target channel, (B, C) classes, (B, N) box scores."""
    return postprocess_task(raw, card, height, width, batch).prob
