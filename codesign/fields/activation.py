"""Bounded density activations shared by the fields.

* ``"trunc_exp"`` (the grid field's default): ``sigma = exp(min(h, 15))``. The forward is capped at
  ``e^15 ~ 3.3e6`` per metre (far above any opaque surface's need, and finite in float32 so
  ``sigma * delta`` never overflows); the backward uses ``exp(clamp(h, -15, 15))`` so the gradient is bounded
  and, unlike a hard clamp, stays non-zero above the cap so an over-shot density can come back down.
  Exponential density is what grid fields use because a small change of the raw output spans decades of
  density (a sharp surface needs sigma ~ 1e3-1e4 / m).
* ``"softplus"`` (the NerfMLP default): ``sigma = softplus(h)``; smooth, gradient in (0, 1), never saturates
  to a dead unit the way NeRF's ReLU can.
"""

from __future__ import annotations

from typing import Literal, assert_never

import torch
from torch import Tensor

__all__ = ["DensityActivation", "trunc_exp", "density_activation"]

DensityActivation = Literal["trunc_exp", "softplus"]

_CAP = 15.0


class _TruncExp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, h: Tensor) -> Tensor:  # noqa: D401
        ctx.save_for_backward(h)
        return torch.exp(h.clamp_max(_CAP))

    @staticmethod
    def backward(ctx, g: Tensor) -> Tensor:
        (h,) = ctx.saved_tensors
        return g * torch.exp(h.clamp(-_CAP, _CAP))


def trunc_exp(h: Tensor) -> Tensor:
    """Truncated exponential: forward ``exp(min(h, 15))``, gradient ``exp(clamp(h, -15, 15))``."""
    return _TruncExp.apply(h)


def density_activation(h: Tensor, kind: DensityActivation) -> Tensor:
    """Map a raw density output ``h`` (N,) to ``sigma >= 0`` (N,) with the chosen bounded activation."""
    if kind == "trunc_exp":
        return trunc_exp(h)
    elif kind == "softplus":
        return torch.nn.functional.softplus(h)
    else:
        assert_never(kind)
