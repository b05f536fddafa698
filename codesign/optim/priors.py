"""Priors of base-field training: a scale- and shift-invariant depth loss, per-image appearance transforms, and
depth at a capture's structure-from-motion keypoints. :func:`codesign.optim.train.train_field` turns them on
(``depth_prior_weight``, ``appearance_embedding``, ``sfm_depth_weight``; the scene file's ``[train]`` keys of
the same names); :mod:`codesign.pose` re-exports the first two for pose-free and noisy-pose training.

**Keypoint depth** (DS-NeRF, Deng et al. 2022): where a photo saw a structure-from-motion point, its pixel's
ray should end there. The target is a narrow normal distribution of the ray's termination distance around
the point's distance ``D`` (standard deviation ``sigma_rel * D``: triangulated depth is uncertain in
proportion to it), integrated over each of the ray's bins, and the loss is its cross-entropy with the
rendered weights, ``-sum_i p_i log(w_i + eps)`` (:func:`keypoint_depth_loss`): it is least when the weights
*are* that distribution, so it pulls weight onto the surface and out of the free space in front of it,
which a loss on the expected depth alone does not (a bimodal ray can have the right mean).

**Depth prior** (MiDaS's scale-and-shift-invariant loss, as NoPe-NeRF / BARF-WD use it with monocular
depth): a depth map known only up to an affine map — a monocular network's output, or synthetic depth in
other units — is first aligned to the rendered depth by least squares,

    (s, t) = argmin_{s, t} sum_i m_i (s g_i + t - d_i)^2      (closed form: a 2x2 normal system)

and the loss is the (masked) mean of ``|s g + t - d|^2`` (``"l2"``) or ``|s g + t - d|`` (``"l1"``), in the
rendered depth's units. It is exactly invariant to ``g -> a g + b``. ``s, t`` are differentiable functions
of ``d`` (for ``"l2"`` the gradient equals the one with ``s, t`` held fixed, by the envelope theorem).

**Appearance** (NeRF-W's per-image appearance, as a colour transform): each image ``i`` gets an affine map
of the rendered colour ``c' = (I + A_i) c + b_i`` with ``A_i`` (3, 3) and ``b_i`` (3,) zero-initialised, so
it starts as the identity (bit for bit) and absorbs exposure / white-balance differences between images
instead of the geometry or the poses doing so. Applied to the object's colour under a composite over a
background (:meth:`AppearanceTransform.composite`), it is exactly the transform of every sample's colour
(``sum_k w_k ((I + A) c_k + b) = (I + A) sum_k w_k c_k + b * opacity``), and the background stays as it is.

Example:
    >>> d = torch.rand(100) + 1.0
    >>> float(scale_shift_invariant_depth_loss(d, 3.0 * d - 2.0)) < 1e-10
    True
"""

from __future__ import annotations

from typing import Literal, assert_never

import torch
from torch import Tensor, nn

__all__ = [
    "align_scale_shift",
    "scale_shift_invariant_depth_loss",
    "grouped_scale_shift_invariant_depth_loss",
    "DepthPriorLoss",
    "AppearanceTransform",
    "keypoint_depth_loss",
]

DepthLossKind = Literal["l2", "l1"]


def align_scale_shift(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Least-squares ``(s, t)`` with ``s * target + t ≈ pred`` over the last dim.

    Args:
        pred: (..., N) rendered depth; target: (..., N) depth up to an affine map; mask: (..., N) weights
            in [0, 1] (default all ones).

    Returns:
        ``s (...,)``, ``t (...,)``. A target that is constant over the mask cannot fix a scale: then
        ``s = 0`` and ``t`` is the masked mean of ``pred``.
    """
    if pred.shape != target.shape:
        raise ValueError(f"align_scale_shift: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    m = torch.ones_like(pred) if mask is None else mask.to(pred)
    if m.shape != pred.shape:
        raise ValueError(f"align_scale_shift: mask {tuple(m.shape)} must match pred {tuple(pred.shape)}")
    n = m.sum(-1)
    if bool((n <= 0).any()):
        raise ValueError("align_scale_shift: the mask selects no pixel in at least one depth map")
    # Centred form of the normal equations: s = cov(g, d) / var(g), t = mean(d) - s mean(g).
    mg = (m * target).sum(-1) / n
    md = (m * pred).sum(-1) / n
    gc = target - mg[..., None]
    dc = pred - md[..., None]
    var = (m * gc * gc).sum(-1)
    cov = (m * gc * dc).sum(-1)
    # var is 0 only for a constant target (no scale information); the floor, far below any real depth
    # spread (eps times the squared magnitude), only avoids 0/0 there, and s is then exactly 0.
    floor = torch.finfo(pred.dtype).eps * (m * target * target).sum(-1).clamp_min(torch.finfo(pred.dtype).tiny)
    degenerate = var <= floor
    s = torch.where(degenerate, torch.zeros_like(cov), cov / torch.where(degenerate, torch.ones_like(var), var))
    t = md - s * mg
    return s, t


def scale_shift_invariant_depth_loss(
    pred: Tensor, target: Tensor, mask: Tensor | None = None, kind: DepthLossKind = "l2"
) -> Tensor:
    """Masked mean residual after aligning ``target`` to ``pred`` by scale and shift (see the module docstring).

    Args:
        pred: (..., N) rendered depth (e.g. one ray batch of one image per leading index).
        target: (..., N) prior depth, known up to scale and shift.
        mask: (..., N) weights (pixels with valid prior depth / on the object).
        kind: ``"l2"`` (squared residual) or ``"l1"`` (absolute residual).

    Returns:
        scalar loss, differentiable w.r.t. ``pred``.
    """
    s, t = align_scale_shift(pred, target, mask)
    m = torch.ones_like(pred) if mask is None else mask.to(pred)
    r = s[..., None] * target + t[..., None] - pred
    match kind:
        case "l2":
            per = r * r
        case "l1":
            per = r.abs()
        case _:
            assert_never(kind)
    return (m * per).sum() / m.sum()


def grouped_scale_shift_invariant_depth_loss(
    pred: Tensor, target: Tensor, group: Tensor, mask: Tensor | None = None, kind: DepthLossKind = "l2"
) -> Tensor:
    """The loss of :func:`scale_shift_invariant_depth_loss` with one ``(s, t)`` per group (image) of rays.

    For a ray batch drawn across images: ``pred``, ``target``, ``mask`` (R,) and ``group`` (R,) integer image
    index. Groups with fewer than 2 valid rays (nothing to fit) contribute nothing. Returns a scalar.
    """
    if not (pred.shape == target.shape == group.shape) or pred.ndim != 1:
        raise ValueError(
            f"grouped depth loss: pred, target, group must all be (R,), got {tuple(pred.shape)}, "
            f"{tuple(target.shape)}, {tuple(group.shape)}"
        )
    m = torch.ones_like(pred) if mask is None else mask.to(pred).reshape(-1)
    if m.shape != pred.shape:
        raise ValueError(f"grouped depth loss: mask {tuple(m.shape)} must match pred {tuple(pred.shape)}")
    _, inv = torch.unique(group, return_inverse=True)
    G = int(inv.max()) + 1 if inv.numel() else 0
    if G == 0:
        return pred.sum() * 0.0

    def gsum(v: Tensor) -> Tensor:
        return torch.zeros(G, dtype=pred.dtype, device=pred.device).index_add(0, inv, v)

    n = gsum(m)
    ok = n >= 2
    n_s = torch.where(ok, n, torch.ones_like(n))
    mg = gsum(m * target) / n_s
    md = gsum(m * pred) / n_s
    gc = target - mg[inv]
    dc = pred - md[inv]
    var = gsum(m * gc * gc)
    cov = gsum(m * gc * dc)
    # Same floor as align_scale_shift: only a constant target (no scale information) reaches it.
    floor = torch.finfo(pred.dtype).eps * gsum(m * target * target).clamp_min(torch.finfo(pred.dtype).tiny)
    degenerate = var <= floor
    s = torch.where(degenerate, torch.zeros_like(cov), cov / torch.where(degenerate, torch.ones_like(var), var))
    t = md - s * mg
    r = s[inv] * target + t[inv] - pred
    match kind:
        case "l2":
            per = r * r
        case "l1":
            per = r.abs()
        case _:
            assert_never(kind)
    w = m * ok[inv].to(m)
    return (w * per).sum() / w.sum().clamp_min(1.0)


class DepthPriorLoss:
    """An ``extra_losses`` entry of :func:`codesign.optim.train.train_field`: the grouped scale/shift-invariant
    depth loss between the rendered z-depth and the dataset's depth maps, one alignment per image.

    Args:
        weight: multiplier of the loss.
        kind: ``"l2"`` or ``"l1"``.

    Uses ``batch["depth"]`` (0 = no depth there), ``batch["mask"]`` when present, ``batch["view_idx"]`` and
    ``outputs["zdepth"]``.
    """

    def __init__(self, weight: float = 0.1, kind: DepthLossKind = "l2") -> None:
        if weight < 0:
            raise ValueError(f"DepthPriorLoss: weight must be >= 0, got {weight}")
        self.weight, self.kind = float(weight), kind

    def __call__(self, batch: dict[str, Tensor], outputs: dict[str, Tensor]) -> Tensor:
        if "depth" not in batch:
            raise ValueError("DepthPriorLoss: the dataset has no depth maps (ViewDataset.depths is None)")
        target = batch["depth"]
        valid = (target > 0).to(target)
        if "mask" in batch:
            valid = valid * (batch["mask"] > 0.5).to(target)
        loss = grouped_scale_shift_invariant_depth_loss(
            outputs["zdepth"], target, batch["view_idx"], mask=valid, kind=self.kind
        )
        return self.weight * loss


class AppearanceTransform(nn.Module):
    """Per-image affine colour transform ``c' = (I + A_i) c + b_i``, zero-initialised (the identity).

    Args:
        n_images: number of training images.

    Attributes:
        matrix: ``nn.Parameter`` (n, 3, 3) zeros (``A_i``); offset: ``nn.Parameter`` (n, 3) zeros (``b_i``).
    """

    def __init__(self, n_images: int) -> None:
        super().__init__()
        if int(n_images) < 1:
            raise ValueError(f"AppearanceTransform: n_images must be >= 1, got {n_images}")
        self.n_images = int(n_images)
        self.matrix = nn.Parameter(torch.zeros(self.n_images, 3, 3))
        self.offset = nn.Parameter(torch.zeros(self.n_images, 3))

    def _rows(self, view_idx: Tensor, rgb: Tensor) -> tuple[Tensor, Tensor]:
        """The transforms ``A`` (R, 3, 3) and ``b`` (R, 3) of the rays' images, after checking the arguments."""
        if rgb.ndim != 2 or rgb.shape[-1] != 3:
            raise ValueError(f"AppearanceTransform: rgb must be (R, 3), got {tuple(rgb.shape)}")
        idx = torch.as_tensor(view_idx, device=rgb.device).long().reshape(-1)
        if idx.shape[0] != rgb.shape[0]:
            raise ValueError(f"AppearanceTransform: view_idx has {idx.shape[0]} entries for {rgb.shape[0]} colours")
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= self.n_images):
            raise ValueError(f"AppearanceTransform: view_idx must lie in [0, {self.n_images})")
        return self.matrix.to(rgb.dtype)[idx], self.offset.to(rgb.dtype)[idx]

    def forward(self, view_idx: Tensor, rgb: Tensor) -> Tensor:
        """Transformed colours (R, 3) for ray colours ``rgb`` (R, 3) of images ``view_idx`` (R,).

        Returns exactly ``rgb`` while the parameters are zero; not clamped (a loss against [0, 1] targets
        keeps it in range; clamp for display).
        """
        A, b = self._rows(view_idx, rgb)
        return rgb + (A @ rgb[..., None])[..., 0] + b

    def composite(self, view_idx: Tensor, rgb: Tensor, opacity: Tensor, background: Tensor) -> Tensor:
        """Rendered colours ``rgb`` (R, 3), composited over ``background`` ((3,) or (R, 3)) with ``opacity`` (R,),
        with the object's part transformed by each ray's image transform and the background left as it is:
        ``c' = rgb + A_i (rgb - (1 - opacity) bg) + b_i opacity``. Exactly ``rgb`` while the parameters are zero."""
        A, b = self._rows(view_idx, rgb)
        if opacity.shape != rgb.shape[:1]:
            raise ValueError(f"AppearanceTransform: opacity must be ({rgb.shape[0]},), got {tuple(opacity.shape)}")
        obj = rgb - (1.0 - opacity)[:, None] * background.to(rgb)
        return rgb + (A @ obj[..., None])[..., 0] + b * opacity[:, None]

    @torch.no_grad()
    def centre_(self) -> "AppearanceTransform":
        """Subtract the mean transform over the images (in place), so the transforms average to the identity.

        A field trained under the transforms can shift all its colours by some map ``G`` and every transform by
        its inverse at no cost; with centred transforms (called after each optimiser step) that freedom is
        gone to first order, and the field's own colours are the images' mean appearance.
        """
        self.matrix.sub_(self.matrix.mean(0, keepdim=True))
        self.offset.sub_(self.offset.mean(0, keepdim=True))
        return self

    def penalty(self) -> Tensor:
        """Mean squared size of the transforms: a small weight on it keeps them near the identity."""
        return (self.matrix**2).mean() + (self.offset**2).mean()


def keypoint_depth_loss(
    t: Tensor, weights: Tensor, target: Tensor, sigma_rel: float = 0.02, eps: float = 1e-5
) -> Tensor:
    """DS-NeRF's keypoint depth loss (see the module doc), mean over rays.

    ``t`` (R, S+1) bin edges along each ray, ``weights`` (R, S) the rendered weights of those bins,
    ``target`` (R,) each ray's keypoint distance (same units as ``t``). Rays whose target lies outside their
    bins carry no loss.
    """
    sigma = (sigma_rel * target).clamp_min(1e-6)[:, None]
    cdf = torch.special.ndtr((t.detach() - target[:, None]) / sigma)
    p = cdf[:, 1:] - cdf[:, :-1]
    total = p.sum(-1, keepdim=True)
    valid = total[:, 0] > 1e-3
    p = p / total.clamp_min(1e-12)
    ce = -(p * torch.log(weights + eps)).sum(-1)
    return (ce * valid).sum() / valid.sum().clamp_min(1)
