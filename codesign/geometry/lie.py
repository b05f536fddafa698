"""Exponential and logarithm maps of SO(3) and SE(3), safe at the identity and near a half turn.

Conventions:

* ``w`` (..., 3) is an axis-angle vector (rotation by ``theta = |w|`` about ``w / theta``, right-handed).
* ``xi`` (..., 6) is a twist ordered ``[rho, w]``: **translation part first** (``rho``, 3 values), then the
  rotation part (``w``). This is the order of nerfstudio's ``exp_map_SE3`` and of BARF's ``se3`` (``[w, u]``
  there has rotation first, so swap halves when porting BARF numbers).
* ``T`` (..., 4, 4) is a rigid transform ``[[R, t], [0, 0, 0, 1]]``.

Maths (``W = skew(w)``, ``theta = |w|``)::

    so3_exp(w)  = I + A W + B W^2,          A = sin(theta)/theta,   B = (1 - cos(theta))/theta^2
    se3_exp(xi) = [[so3_exp(w), V rho], [0, 1]],   V = I + B W + C W^2,   C = (theta - sin(theta))/theta^3
    se3_log(T)  = [V^-1 t, so3_log(R)],   V^-1 = I - W/2 + D W^2,   D = (1 - (theta/2) cot(theta/2)) / theta^2

Numerical safety (what a pose optimiser relies on):

* Below a switch on ``theta^2`` the coefficients A, B, C, D are evaluated by their Taylor series in
  ``theta^2`` (a polynomial: value, gradient and Hessian are exact and finite at ``theta = 0``). The closed
  forms are evaluated on a *safe* input (``theta^2`` replaced by 1 where the series is used), so the branch
  that ``torch.where`` discards never produces ``inf``/``nan`` whose gradient would poison the sum.
* ``so3_log`` goes through the unit quaternion of ``R`` found by Shepperd's largest-diagonal method: the
  quaternion component with the largest magnitude is found from a diagonal combination (always >= 1/4 of
  the sum 4, so its square root is well-conditioned), and the other three from the symmetric and
  antisymmetric parts of ``R``. Near a half turn (``theta -> pi``) the antisymmetric part vanishes, but
  the symmetric part still fixes the axis, so the log stays accurate at ``theta = pi - 1e-6``. The angle is
  ``theta = 2 atan2(|v|, q_w)`` (no ``acos`` with its infinite slope at +-1). Exactly at ``theta = pi`` the
  sign of ``w`` is ambiguous; either answer is returned.

Example:
    >>> w = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    >>> torch.allclose(so3_log(so3_exp(w)), w)
    True
    >>> se3_exp(torch.zeros(6)).equal(torch.eye(4))
    True
"""

from __future__ import annotations

from fractions import Fraction
from math import factorial

import torch
from torch import Tensor

__all__ = ["skew", "vee", "so3_exp", "so3_log", "se3_exp", "se3_log", "so3_left_jacobian"]

# Switch on theta^2 between the Taylor series and the closed forms. At theta^2 = 0.2 seven terms of each series
# are accurate to ~1e-17 relative (the next term is theta^14 / 15!), while the closed forms lose at most
# ~6 eps / theta^2 ~ 7e-15 (float64) / 4e-6 (float32) to cancellation; their first and second derivatives
# (a pose optimiser's gradient and Gauss-Newton/Hessian terms) lose ~eps / theta^4 and ~eps / theta^6.
_SWITCH_THETA2 = 0.2
_N_TERMS = 7

# sin(t)/t, (1 - cos t)/t^2, (t - sin t)/t^3 as series in t^2: sum_k (-1)^k t^(2k) / (2k + j)!, j = 1, 2, 3.
_A_COEFFS = [(-1) ** k / factorial(2 * k + 1) for k in range(_N_TERMS)]
_B_COEFFS = [(-1) ** k / factorial(2 * k + 2) for k in range(_N_TERMS)]
_C_COEFFS = [(-1) ** k / factorial(2 * k + 3) for k in range(_N_TERMS)]

# D = (1 - (t/2) cot(t/2)) / t^2 = -sum_{n>=1} (-1)^n B_2n t^(2n-2) / (2n)!  (B_2n: Bernoulli numbers), since
# x cot x = sum_n (-1)^n 2^2n B_2n x^2n / (2n)!. Its radius of convergence is 2 pi, so the terms shrink by
# ~theta^2 / (4 pi^2) each: nine terms are exact to float64 at the switch.
_BERNOULLI_2N = [
    Fraction(1, 6),
    Fraction(-1, 30),
    Fraction(1, 42),
    Fraction(-1, 30),
    Fraction(5, 66),
    Fraction(-691, 2730),
    Fraction(7, 6),
    Fraction(-3617, 510),
    Fraction(43867, 798),
]
_D_COEFFS = [float(-((-1) ** n) * b / factorial(2 * n)) for n, b in enumerate(_BERNOULLI_2N, start=1)]

# Switch on |v|^2 (v: quaternion vector part, |v| = sin(theta/2)) for the log's factor theta / |v|.
# The closed form 2 atan2(|v|, q_w) / |v| has no cancellation in value, only in its derivatives (~eps/|v|^2);
# the series 2/q_w * sum_k (-1)^k x^2k / (2k+1), x^2 = |v|^2/q_w^2, with 8 terms is exact to ~1e-17 there.
_LOG_SWITCH_V2 = 1e-2
_ATAN_COEFFS = [(-1) ** k / (2 * k + 1) for k in range(8)]


def _horner(x: Tensor, coeffs: list[float]) -> Tensor:
    """sum_k coeffs[k] x^k, evaluated by Horner's rule."""
    out = torch.full_like(x, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        out = out * x + c
    return out


def _check_last(x: Tensor, n: int, name: str, fn: str) -> None:
    if not isinstance(x, Tensor):
        raise ValueError(f"{fn}: {name} must be a torch.Tensor, got {type(x).__name__}")
    if x.shape[-1:] != (n,):
        raise ValueError(f"{fn}: {name} must have shape (..., {n}), got {tuple(x.shape)}")


def _check_mat(x: Tensor, n: int, name: str, fn: str) -> None:
    if not isinstance(x, Tensor):
        raise ValueError(f"{fn}: {name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim < 2 or x.shape[-2:] != (n, n):
        raise ValueError(f"{fn}: {name} must have shape (..., {n}, {n}), got {tuple(x.shape)}")


def skew(w: Tensor) -> Tensor:
    """Cross-product matrix: ``skew(w) @ v == cross(w, v)``.

    Args:
        w: (..., 3).

    Returns:
        (..., 3, 3) antisymmetric ``[[0, -w3, w2], [w3, 0, -w1], [-w2, w1, 0]]``; linear, differentiable.
    """
    _check_last(w, 3, "w", "skew")
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*w.shape[:-1], 3, 3)


def vee(W: Tensor) -> Tensor:
    """Inverse of :func:`skew` on the antisymmetric part: (..., 3, 3) -> (..., 3)."""
    _check_mat(W, 3, "W", "vee")
    return 0.5 * torch.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], dim=-1
    )


def _coeffs(theta2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """A, B, C of the module docstring at ``theta^2`` (...,), safe (finite value and derivatives) everywhere."""
    small = theta2 < _SWITCH_THETA2
    # Safe input: the closed forms never see theta^2 < switch, so no 0/0 on the discarded branch.
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(t2)
    s, c = torch.sin(t), torch.cos(t)
    a_closed = s / t
    b_closed = (1.0 - c) / t2
    c_closed = (t - s) / (t2 * t)
    a = torch.where(small, _horner(theta2, _A_COEFFS), a_closed)
    b = torch.where(small, _horner(theta2, _B_COEFFS), b_closed)
    cc = torch.where(small, _horner(theta2, _C_COEFFS), c_closed)
    return a, b, cc


def so3_exp(w: Tensor) -> Tensor:
    """Rotation matrices from axis-angle vectors (Rodrigues).

    Args:
        w: (..., 3) axis-angle; any magnitude (the map is 2 pi periodic along each axis).

    Returns:
        R (..., 3, 3), differentiable (twice, finitely, also at ``w = 0``). ``so3_exp(0)`` is exactly ``I``.
    """
    _check_last(w, 3, "w", "so3_exp")
    a, b, _ = _coeffs((w * w).sum(-1))
    W = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_left_jacobian(w: Tensor) -> Tensor:
    """Left Jacobian ``V = I + B W + C W^2`` of SO(3) (the matrix that maps ``rho`` to the translation).

    Args:
        w: (..., 3).

    Returns:
        (..., 3, 3), exactly ``I`` at ``w = 0``.
    """
    _check_last(w, 3, "w", "so3_left_jacobian")
    _, b, c = _coeffs((w * w).sum(-1))
    W = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + b[..., None, None] * W + c[..., None, None] * (W @ W)


def _quaternion(R: Tensor) -> Tensor:
    """Unit quaternion (..., 4) as (w, x, y, z) with w >= 0, by Shepperd's largest-diagonal method."""
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    # 4 q_i^2 for i = w, x, y, z; they sum to 4 for a rotation, so the largest is >= 1.
    diag = torch.stack([1.0 + tr, 1.0 + r00 - r11 - r22, 1.0 - r00 + r11 - r22, 1.0 - r00 - r11 + r22], dim=-1)
    pick = diag.argmax(-1, keepdim=True)
    # Safe input for the square roots: the candidates not picked may be ~0 or negative (their sqrt would
    # have an infinite or nan slope); 0.25 is below every picked value (>= 1) so the picked one is untouched.
    big = 0.5 * torch.sqrt(diag.clamp_min(0.25))  # |q_i| for each candidate i, (..., 4)
    aw = R[..., 2, 1] - R[..., 1, 2]  # 4 q_w q_x
    bw = R[..., 0, 2] - R[..., 2, 0]  # 4 q_w q_y
    cw = R[..., 1, 0] - R[..., 0, 1]  # 4 q_w q_z
    xy = R[..., 0, 1] + R[..., 1, 0]  # 4 q_x q_y
    xz = R[..., 0, 2] + R[..., 2, 0]  # 4 q_x q_z
    yz = R[..., 1, 2] + R[..., 2, 1]  # 4 q_y q_z
    qw_b, qx_b, qy_b, qz_b = big.unbind(-1)
    cands = torch.stack(
        [
            torch.stack([qw_b, aw / (4 * qw_b), bw / (4 * qw_b), cw / (4 * qw_b)], dim=-1),
            torch.stack([aw / (4 * qx_b), qx_b, xy / (4 * qx_b), xz / (4 * qx_b)], dim=-1),
            torch.stack([bw / (4 * qy_b), xy / (4 * qy_b), qy_b, yz / (4 * qy_b)], dim=-1),
            torch.stack([cw / (4 * qz_b), xz / (4 * qz_b), yz / (4 * qz_b), qz_b], dim=-1),
        ],
        dim=-2,
    )  # (..., 4 candidates, 4 components)
    q = torch.gather(cands, -2, pick[..., None].expand(*pick.shape[:-1], 1, 4)).squeeze(-2)
    # q and -q are the same rotation; q_w >= 0 puts theta in [0, pi].
    return torch.where(q[..., :1] < 0, -q, q)


def so3_log(R: Tensor) -> Tensor:
    """Axis-angle vectors of rotation matrices, ``|w| in [0, pi]``.

    Args:
        R: (..., 3, 3) rotations (orthonormality is assumed, not enforced; use
            ``torch.linalg.svd`` first for noisy matrices).

    Returns:
        w (..., 3); differentiable with finite gradient and Hessian at ``R = I`` and for angles up to
        ``pi - 1e-6`` (the log is discontinuous at exactly ``pi``, where ``w`` and ``-w`` meet).
    """
    _check_mat(R, 3, "R", "so3_log")
    q = _quaternion(R)
    qw, v = q[..., 0], q[..., 1:]
    v2 = (v * v).sum(-1)
    small = v2 < _LOG_SWITCH_V2
    # Near the identity q_w ~ 1 (>= 0.99 below the switch), so dividing by it is safe.
    qw_s = torch.where(small, qw, torch.ones_like(qw))
    series = (2.0 / qw_s) * _horner(v2 / (qw_s * qw_s), _ATAN_COEFFS)
    v2_s = torch.where(small, torch.ones_like(v2), v2)
    vn = torch.sqrt(v2_s)
    closed = 2.0 * torch.atan2(vn, qw) / vn
    factor = torch.where(small, series, closed)  # theta / |v| = theta / sin(theta / 2)
    return factor[..., None] * v


def se3_exp(xi: Tensor) -> Tensor:
    """Rigid transforms from twists ``xi = [rho, w]`` (translation part first, see the module docstring).

    Args:
        xi: (..., 6).

    Returns:
        T (..., 4, 4) ``[[so3_exp(w), V rho], [0, 1]]``; exactly ``I`` at ``xi = 0``; value, gradient and
        Hessian finite everywhere (including ``w = 0``).
    """
    _check_last(xi, 6, "xi", "se3_exp")
    rho, w = xi[..., :3], xi[..., 3:]
    a, b, c = _coeffs((w * w).sum(-1))
    W = skew(w)
    W2 = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    R = eye + a[..., None, None] * W + b[..., None, None] * W2
    V = eye + b[..., None, None] * W + c[..., None, None] * W2
    t = (V @ rho[..., None])[..., 0]
    top = torch.cat([R, t[..., None]], dim=-1)
    bottom = torch.zeros(*xi.shape[:-1], 1, 4, dtype=xi.dtype, device=xi.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def se3_log(T: Tensor) -> Tensor:
    """Twists ``[rho, w]`` (translation part first) of rigid transforms, the inverse of :func:`se3_exp`.

    Args:
        T: (..., 4, 4) rigid transforms (the last row is not read).

    Returns:
        xi (..., 6) with ``|w| in [0, pi]``; safe at the identity and near a half turn like :func:`so3_log`.
    """
    _check_mat(T, 4, "T", "se3_log")
    w = so3_log(T[..., :3, :3])
    theta2 = (w * w).sum(-1)
    small = theta2 < _SWITCH_THETA2
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    th = torch.sqrt(t2)
    half = 0.5 * th
    # (theta/2) cot(theta/2) = (theta/2) cos(theta/2) / sin(theta/2); sin(theta/2) > 0 for theta in (0, pi].
    d_closed = (1.0 - half * torch.cos(half) / torch.sin(half)) / t2
    d = torch.where(small, _horner(theta2, _D_COEFFS), d_closed)
    W = skew(w)
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    V_inv = eye - 0.5 * W + d[..., None, None] * (W @ W)
    rho = (V_inv @ T[..., :3, 3:])[..., 0]
    return torch.cat([rho, w], dim=-1)
