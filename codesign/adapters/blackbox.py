"""Black-box estimators: onnxruntime forward, gradients estimated from queries (SPSA / NES).

For a network ``f`` that gives no gradients, the vector-Jacobian product the backward pass needs,
``Jᵀg`` for the incoming output gradient ``g``, is estimated from antithetic probes along random directions
``u`` (Rademacher ±1 for SPSA, standard normal for NES), with ``E[u uᵀ] = I``::

    Jᵀg ≈ 1/K Σ_k u_k · ⟨g, f(x + σu_k) − f(x − σu_k)⟩ / (2σ)

using ``2K = queries`` network evaluations per backward pass. Each batch element gets its own directions,
all probed in the same network call. Directions may be drawn at ``1/downsample`` resolution and upsampled
bilinearly: the estimate then lives in the span of smooth directions, which needs far fewer queries for the
same cosine to the true gradient (images and co-design perturbations are smooth); ``downsample = 1`` probes
every input value. The random stream is seeded (``[blackbox] seed``): the same calls give the same numbers.

The estimator is a :class:`torch.autograd.Function` between the (exact, differentiable) preprocessing and
postprocessing, so a co-design loop calls ``loss.backward()`` on it like on any other estimator.
"""

from __future__ import annotations

import io
from typing import Any, Callable, Literal, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from typing_extensions import assert_never

from codesign.adapters.base import Estimator
from codesign.adapters.card import BlackBoxSpec, EstimatorCard
from codesign.errors import InputError

__all__ = ["BlackBoxEstimator", "estimate_vjp", "load_blackbox_estimator", "Method"]

Method = Literal["spsa", "nes"]


def _directions(shape: tuple[int, ...], method: Method, downsample: int, generator: torch.Generator,
                dtype: torch.dtype, spatial: tuple[int, int]) -> Tensor:
    """Random probe directions of ``shape`` (..., C, H, W) with E[u uᵀ] ≈ I on their span."""
    h, w = spatial
    lo = (max(1, round(h / downsample)), max(1, round(w / downsample)))
    small_shape = (*shape[:-2], *lo)
    if method == "spsa":
        u = torch.randint(0, 2, small_shape, generator=generator).to(dtype) * 2 - 1
    elif method == "nes":
        u = torch.randn(small_shape, generator=generator, dtype=dtype)
    else:
        assert_never(method)
    if lo != (h, w):
        flat = u.reshape(-1, 1, *lo)
        u = F.interpolate(flat, size=(h, w), mode="bilinear", align_corners=False).reshape(*shape[:-2], h, w)
    return u


def estimate_vjp(fn: Callable[[Tensor], Sequence[Tensor]], x: Tensor, grads: Sequence[Tensor | None], *,
                 spec: BlackBoxSpec, method: Method = "spsa", generator: torch.Generator | None = None,
                 channels_last: bool = False) -> Tensor:
    """Estimate ``Σ_j J_jᵀ g_j`` for a batched black box ``fn: x -> outputs`` from ``spec.queries`` evaluations.

    Args:
        fn: (B, ...) → list of output tensors, each with batch first; no gradients needed.
        x: the point (B, C, H, W) or, with ``channels_last``, (B, H, W, C).
        grads: incoming gradient per output (None = no gradient for that output).
        spec: the card's ``[blackbox]`` settings: ``queries`` (even: antithetic pairs = queries / 2), ``sigma``
            (finite-difference step in ``x`` units), ``downsample`` (directions drawn at 1/downsample spatial
            resolution; 1 = full resolution).
        generator: the direction stream (``None``: a fresh one seeded with ``spec.seed``).

    Returns:
        gradient estimate shaped like ``x``.
    """
    queries, sigma, downsample = spec.queries, spec.sigma, spec.downsample
    if queries < 2 or queries % 2:
        raise ValueError(f"black-box gradient: queries must be an even number >= 2, got {queries}")
    pairs = queries // 2
    g = torch.Generator().manual_seed(spec.seed) if generator is None else generator
    b = x.shape[0]
    xc = x.permute(0, 3, 1, 2) if channels_last else x
    spatial = (xc.shape[-2], xc.shape[-1])
    est = torch.zeros_like(xc, dtype=torch.float64)
    # probe in chunks so one network call sees at most ~64 images
    chunk = max(1, 64 // max(1, b))
    done = 0
    while done < pairs:
        k = min(chunk, pairs - done)
        u = _directions((k, *xc.shape), method, downsample, g, torch.float64, spatial)  # (k, B, C, H, W)
        pert = (sigma * u).to(x.dtype)
        probe = torch.cat([(xc.unsqueeze(0) + pert).reshape(-1, *xc.shape[1:]),
                           (xc.unsqueeze(0) - pert).reshape(-1, *xc.shape[1:])], 0)
        if channels_last:
            probe = probe.permute(0, 2, 3, 1)
        outs = fn(probe)
        dirderiv = torch.zeros(k, b, dtype=torch.float64)
        for out, go in zip(outs, grads):
            if go is None:
                continue
            out = out.to(torch.float64).reshape(2, k, b, -1)
            diff = (out[0] - out[1]) / (2 * sigma)  # (k, B, n)
            dirderiv += (diff * go.to(torch.float64).reshape(1, b, -1)).sum(-1)
        est += (dirderiv.view(k, b, 1, 1, 1) * u).sum(0)
        done += k
    est = est / pairs
    if channels_last:
        est = est.permute(0, 2, 3, 1)
    return est.to(x.dtype)


class _BlackBoxFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, est: "BlackBoxEstimator") -> Any:
        outs = est.query(x.detach())
        ctx.save_for_backward(x)
        ctx.est = est
        return tuple(outs)

    @staticmethod
    def backward(ctx, *grads: Tensor):
        (x,) = ctx.saved_tensors
        est: BlackBoxEstimator = ctx.est
        grad = estimate_vjp(est.query, x.detach(), grads, spec=est.spec, method=est.method, generator=est.generator,
                            channels_last=est.card.input.layout == "NHWC")
        return grad, None


class BlackBoxEstimator(Estimator):
    """An estimator whose network is only queried (onnxruntime); gradients by SPSA/NES (see module docs).

    ``network(x: np.ndarray float32) -> list[np.ndarray]`` is any batched black box; by default an
    onnxruntime session of the card's ONNX file. ``queries_used`` counts network images evaluated.
    """

    def __init__(self, card: EstimatorCard, network: Callable[[np.ndarray], Sequence[np.ndarray]],
                 output_names: Sequence[str] = (), fixed_batch: int | None = None):
        super().__init__(card)
        if card.gradient not in ("spsa", "nes"):
            raise InputError(f"estimator card {card.label}: BlackBoxEstimator needs estimator.gradient = 'spsa' or 'nes'")
        self.method: Method = card.gradient  # type: ignore[assignment]
        self.spec = card.blackbox
        self.network = network
        self.output_names = tuple(output_names)
        self.fixed_batch = fixed_batch
        self.generator = torch.Generator().manual_seed(card.blackbox.seed)
        self.queries_used = 0
        self._freeze_all()

    def reseed(self, seed: int | None = None) -> None:
        """Restart the direction stream (from the card's seed by default)."""
        self.generator.manual_seed(self.spec.seed if seed is None else seed)

    @torch.no_grad()
    def query(self, x: Tensor) -> list[Tensor]:
        """Evaluate the black box on a network-input batch; outputs as tensors on ``x``'s device/dtype."""
        arr = x.detach().to("cpu", torch.float32).numpy()
        if self.fixed_batch == 1 and arr.shape[0] > 1:
            parts = [self.network(arr[i : i + 1]) for i in range(arr.shape[0])]
            outs = [np.concatenate([p[j] for p in parts], 0) for j in range(len(parts[0]))]
        else:
            outs = list(self.network(arr))
        self.queries_used += arr.shape[0]
        return [torch.from_numpy(np.ascontiguousarray(o)).to(device=x.device, dtype=x.dtype) for o in outs]

    def check_contract(self, seed: int = 0) -> None:
        """The load-time probe (see :class:`Estimator`); its query is not counted and the directions restart."""
        super().check_contract(seed)
        self.queries_used = 0
        self.reseed()

    def run_network(self, x: Tensor) -> Any:
        outs = _BlackBoxFn.apply(x, self)
        return outs[0] if len(outs) == 1 else outs


def load_blackbox_estimator(card: EstimatorCard) -> BlackBoxEstimator:
    """A black-box estimator over onnxruntime for an ONNX card with ``gradient = 'spsa' | 'nes'``."""
    import onnx

    from codesign.adapters.onnx import _graph_batch, load_onnx_model, onnx_session, run_session

    model = load_onnx_model(card)
    buf = io.BytesIO()
    onnx.save(model, buf)
    session = onnx_session(buf.getvalue())
    names = [o.name for o in model.graph.output]
    return BlackBoxEstimator(card, lambda a: run_session(session, a), names, _graph_batch(model))
