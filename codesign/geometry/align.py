"""Similarity alignment of point sets and camera trajectories (Umeyama 1991), and pose error measures.

Used to compare estimated camera poses (pose refinement, structure from motion) with reference poses, which
agree only up to a similarity transform (scale, rotation, translation) of the world frame.

Example:
    >>> src = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
    >>> s, R, t = umeyama(src, 2.0 * src + 1.0)
    >>> round(float(s), 6), torch.allclose(R, torch.eye(3, dtype=torch.float64)), [round(v, 6) for v in t.tolist()]
    (2.0, True, [1.0, 1.0, 1.0])
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["umeyama", "apply_similarity", "rotation_error_deg", "align_cameras", "pose_errors"]


def _rank_check(centred: Tensor, name: str, rtol: float) -> Tensor:
    """Singular values of centred points (N, 3); raise when their rank is below 2 (collinear / coincident)."""
    sv = torch.linalg.svdvals(centred)
    scale = float(sv[0])
    if not math.isfinite(scale):
        raise ValueError(f"umeyama: {name} points contain non-finite values")
    if scale == 0.0 or float(sv[1]) <= rtol * scale:
        raise ValueError(
            f"umeyama: {name} points are (near-)collinear or coincident (singular values of the centred points "
            f"{[round(float(v), 12) for v in sv]}); the rotation is not determined, give >= 3 points that span a plane"
        )
    return sv


def umeyama(src: Tensor, dst: Tensor, with_scale: bool = True, rtol: float | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Least-squares similarity ``dst ≈ s R src + t`` (Umeyama, PAMI 1991), with ``det R = +1``.

    Minimises ``sum_i |dst_i - (s R src_i + t)|^2``. With ``C = (1/N) sum (dst_i - mu_d)(src_i - mu_s)^T = U D V^T``
    and ``S = diag(1, 1, sign(det U det V))``: ``R = U S V^T`` (a rotation, never a reflection, even when
    the best orthogonal fit would be one), ``s = tr(D S) / var_src`` (1 when ``with_scale=False``) and
    ``t = mu_d - s R mu_s``. Coplanar points (rank 2) are fine.

    Args:
        src, dst: (N, 3) corresponding points, N >= 3.
        with_scale: estimate the scale (else s = 1: a rigid fit).
        rtol: relative tolerance of the rank test: the points are rejected when the second singular value of
            the centred points is <= ``rtol`` times the first. Defaults to ``1e3 * eps`` of the dtype.

    Returns:
        ``s ()``, ``R (3, 3)``, ``t (3,)`` in the dtype of ``src`` (computed in float64), differentiable through
        the SVD where the singular values are distinct.

    Raises:
        ValueError: shapes differ or are not (N, 3), N < 3, non-finite values, or either point set is
            (near-)collinear or coincident.
    """
    src, dst = torch.as_tensor(src), torch.as_tensor(dst)
    if src.ndim != 2 or src.shape[-1] != 3 or src.shape != dst.shape:
        raise ValueError(f"umeyama: src and dst must both be (N, 3), got {tuple(src.shape)} and {tuple(dst.shape)}")
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"umeyama: need at least 3 point pairs, got {n}")
    out_dtype = src.dtype if src.is_floating_point() else torch.float64
    if rtol is None:
        rtol = 1e3 * torch.finfo(out_dtype).eps
    a, b = src.to(torch.float64), dst.to(torch.float64)
    mu_a, mu_b = a.mean(0), b.mean(0)
    ac, bc = a - mu_a, b - mu_b
    _rank_check(ac, "src", rtol)
    _rank_check(bc, "dst", rtol)
    cov = bc.T @ ac / n
    U, D, Vh = torch.linalg.svd(cov)
    sign = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    S = torch.ones(3, dtype=torch.float64, device=a.device)
    S = torch.cat([S[:2], sign.reshape(1)])
    R = U @ torch.diag(S) @ Vh
    if with_scale:
        var_a = (ac * ac).sum() / n
        s = (D * S).sum() / var_a
    else:
        s = torch.ones((), dtype=torch.float64, device=a.device)
    t = mu_b - s * (R @ mu_a)
    return s.to(out_dtype), R.to(out_dtype), t.to(out_dtype)


def apply_similarity(points: Tensor, s: Tensor | float, R: Tensor, t: Tensor) -> Tensor:
    """``s R p + t`` for points (..., 3)."""
    return s * (points @ R.transpose(-1, -2)) + t


def rotation_error_deg(R1: Tensor, R2: Tensor) -> Tensor:
    """Geodesic angle in degrees between rotations (..., 3, 3): the rotation angle of ``R1^T R2``.

    Uses ``atan2(|axis part|, cos part)`` rather than ``acos((tr - 1) / 2)``, so the result stays accurate
    near 0 (where acos loses half the digits: ~0.02 deg in float32) and near 180 deg.
    """
    M = R1.transpose(-1, -2) @ R2
    cos = (M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    w = torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)
    sin = torch.linalg.norm(w, dim=-1) / 2.0
    return torch.rad2deg(torch.atan2(sin, cos))


def pose_errors(c2w_a: Tensor, c2w_b: Tensor) -> tuple[Tensor, Tensor]:
    """Per-camera rotation error (N,) in degrees and camera-centre distance (N,) between two (N, 4, 4) pose sets."""
    if c2w_a.shape != c2w_b.shape or c2w_a.shape[-2:] != (4, 4):
        raise ValueError(f"pose_errors: poses must both be (N, 4, 4), got {tuple(c2w_a.shape)} and {tuple(c2w_b.shape)}")
    rot = rotation_error_deg(c2w_a[..., :3, :3], c2w_b[..., :3, :3])
    trans = torch.linalg.norm(c2w_a[..., :3, 3] - c2w_b[..., :3, 3], dim=-1)
    return rot, trans


def align_cameras(
    c2w_est: Tensor, c2w_true: Tensor, with_scale: bool = True
) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor]]:
    """Align estimated cameras to reference ones by a similarity fitted to their centres.

    The similarity ``(s, R, t)`` maps the estimated camera centres onto the true ones (:func:`umeyama`); each
    estimated camera is then moved by it: centre ``c -> s R c + t``, orientation ``R_c -> R R_c`` (the scale
    does not change orientations, so aligned poses stay rigid). Compare the result with :func:`pose_errors`
    (rotation error in degrees, centre distance in the reference's units), as in BARF's evaluation.

    Args:
        c2w_est, c2w_true: (N, 4, 4) camera-to-world poses, N >= 3 with centres not all on one line.

    Returns:
        ``(aligned (N, 4, 4), (s, R, t))``.
    """
    if c2w_est.ndim != 3 or c2w_est.shape != c2w_true.shape or c2w_est.shape[-2:] != (4, 4):
        raise ValueError(
            f"align_cameras: poses must both be (N, 4, 4), got {tuple(c2w_est.shape)} and {tuple(c2w_true.shape)}"
        )
    s, R, t = umeyama(c2w_est[:, :3, 3], c2w_true[:, :3, 3], with_scale=with_scale)
    s, R, t = s.to(c2w_est.dtype), R.to(c2w_est.dtype), t.to(c2w_est.dtype)
    aligned = c2w_est.clone()
    aligned[:, :3, :3] = R @ c2w_est[:, :3, :3]
    aligned[:, :3, 3] = apply_similarity(c2w_est[:, :3, 3], s, R, t)
    return aligned, (s, R, t)
