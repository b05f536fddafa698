"""Differentiable input and output conversions between codesign images and a network's tensors.

Input: float images (B, 3, H, W) sRGB in [0, 1] → resize → channel order → value range → mean/std → layout.
Output: the selected raw tensor → layout to channels-first → resize back to (H, W) → activation → channel.

Every step is plain torch, so gradients flow from the task output back to the image. Resizing is bilinear
(antialiased when shrinking, which torch differentiates too); segmentation scores are resized *before* the
activation so the returned probabilities stay in [0, 1] and softmax stays normalised.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor
from typing_extensions import assert_never

from codesign.adapters.card import EstimatorCard, InputSpec, OutputSpec

__all__ = ["network_size", "preprocess", "select_output", "postprocess"]


def network_size(spec: InputSpec, height: int, width: int) -> tuple[int, int]:
    """(h, w) of the network input for an image of ``height x width``."""
    if spec.size is not None:
        return spec.size[1], spec.size[0]
    m = spec.multiple_of
    assert m is not None
    return max(m, round(height / m) * m), max(m, round(width / m) * m)


def _resize(x: Tensor, hw: tuple[int, int]) -> Tensor:
    """Bilinear resize of (B, C, h, w); antialiased when shrinking."""
    if tuple(x.shape[-2:]) == tuple(hw):
        return x
    shrink = hw[0] < x.shape[-2] or hw[1] < x.shape[-1]
    return F.interpolate(x, size=hw, mode="bilinear", align_corners=False, antialias=shrink)


def preprocess(images: Float[Tensor, "b 3 h w"], spec: InputSpec) -> Tensor:
    """Map sRGB [0, 1] images (B, 3, H, W) to the network's input (B, 3, h, w) or (B, h, w, 3)."""
    x = _resize(images, network_size(spec, images.shape[-2], images.shape[-1]))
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


def select_output(outputs: Any, spec: OutputSpec, card: EstimatorCard, names: Sequence[str] = ()) -> Tensor:
    """Pick the task's tensor from a network's outputs (tensor, tuple/list, or name → tensor mapping).

    ``names`` gives the output names of a tuple-returning network (ONNX graph outputs) for ``[output] name``.
    """
    if isinstance(outputs, Tensor):
        seq, keys = [outputs], list(names[:1])
    elif isinstance(outputs, Mapping):
        keys, seq = list(outputs.keys()), list(outputs.values())
    elif isinstance(outputs, (tuple, list)):
        seq, keys = list(outputs), list(names)
    else:
        raise ValueError(f"estimator {card.label}: network returned {type(outputs).__name__}, expected tensor(s)")
    if spec.name is not None:
        if spec.name not in keys:
            raise ValueError(f"estimator {card.label}: output.name = {spec.name!r} not among outputs {keys}")
        out = seq[keys.index(spec.name)]
    else:
        assert spec.index is not None
        if spec.index >= len(seq):
            raise ValueError(f"estimator {card.label}: output.index = {spec.index} but the network has {len(seq)} output(s)")
        out = seq[spec.index]
    if not isinstance(out, Tensor):
        raise ValueError(f"estimator {card.label}: selected output is {type(out).__name__}, not a tensor")
    return out


def _activate(x: Tensor, activation: str, dim: int) -> Tensor:
    if activation == "sigmoid":
        return torch.sigmoid(x)
    if activation == "softmax":
        return torch.softmax(x, dim=dim)
    if activation == "none":
        return x
    raise ValueError(f"unknown activation {activation!r}")


def postprocess(raw: Tensor, card: EstimatorCard, height: int, width: int, batch: int) -> Tensor:
    """Selected raw output → task output: (B, H, W) probability of the target channel, or (B, C) probabilities.

    Raises ValueError naming the card and the tensor for a wrong rank, batch or a missing channel, and for
    NaN/inf values.
    """
    spec = card.output
    if not torch.isfinite(raw).all():
        n = int((~torch.isfinite(raw)).sum())
        raise ValueError(f"estimator {card.label}: output tensor {tuple(raw.shape)} has {n} NaN/inf value(s)")
    if raw.ndim == 0 or raw.shape[0] != batch:
        raise ValueError(f"estimator {card.label}: output tensor {tuple(raw.shape)} does not have batch size {batch} first")
    task = card.task
    if task == "classification":
        if raw.ndim != 2:
            raise ValueError(f"estimator {card.label}: classification output tensor has shape {tuple(raw.shape)}, expected (B, C)")
        if spec.channel >= raw.shape[1]:
            raise ValueError(f"estimator {card.label}: output.channel = {spec.channel} but the output has {raw.shape[1]} classes")
        return _activate(raw, spec.activation, dim=1)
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
        if spec.activation == "softmax":
            prob = _activate(_resize(raw, (height, width)), "softmax", dim=1)[:, spec.channel]
        else:
            prob = _activate(_resize(raw[:, spec.channel : spec.channel + 1], (height, width)), spec.activation, dim=1)[:, 0]
        return prob
    assert_never(task)

