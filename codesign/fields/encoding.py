"""Input encodings for coordinate networks: positional encoding with BARF's coarse-to-fine window, the
integrated positional encoding of mip-NeRF, the Gaussian of a conical frustum, and real spherical harmonics
for view directions.

Positional encoding (seed 000, eq. 1), for ``x`` already normalised to about ``[-1, 1]``::

    gamma(x)   = [x, gamma_0(x), ..., gamma_{L-1}(x)]            in R^{3 + 6L}
    gamma_k(x) = [cos(2^k pi x), sin(2^k pi x)]                 in R^6

Coarse-to-fine window (BARF; seed 000 eqs. 2-3): band ``k`` is scaled by ``w_k(rho)``::

    w_k(rho) = 0                              if rho < k
             = (1 - cos((rho - k) pi)) / 2     if 0 <= rho - k < 1
             = 1                              if rho - k >= 1

so ``w_k(k) = 0``, ``w_k(k + 0.5) = 0.5``, ``w_k(k + 1) = 1``; ``rho`` runs from 0 to ``L`` during training.

Integrated positional encoding (mip-NeRF): for a Gaussian ``x ~ N(mu, diag(s2))`` the expectations are
``E[sin(a x)] = sin(a mu) exp(-a^2 s2 / 2)`` and ``E[cos(a x)] = cos(a mu) exp(-a^2 s2 / 2)`` with
``a = 2^k pi``; with ``s2 -> 0`` it is exactly the positional encoding. Frequencies the pixel footprint
cannot resolve are attenuated, which is what lets a field trained at one resolution render at another.

Example:
    >>> pe = PositionalEncoding(n_freqs=4)
    >>> pe(torch.zeros(5, 3)).shape
    torch.Size([5, 27])
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = [
    "PositionalEncoding",
    "IntegratedPositionalEncoding",
    "SphericalHarmonics",
    "c2f_weights",
    "conical_frustum_gaussian",
    "pixel_radius",
    "aabb_normalize",
    "check_aabb",
    "real_sh",
    "real_sh_constants",
]


def c2f_weights(rho: float | Tensor, n_freqs: int) -> Tensor:
    """BARF's coarse-to-fine weights ``w_k(rho)`` for ``k = 0..n_freqs-1`` (seed 000 eq. 3).

    Args:
        rho: progress in ``[0, n_freqs]`` (a float or a 0-d tensor); values outside are clamped by the cases.
        n_freqs: number of frequency bands L.

    Returns:
        (n_freqs,) float64 weights in [0, 1] (cast by the caller).

    Example:
        >>> [round(w, 9) for w in c2f_weights(1.5, 3).tolist()]
        [1.0, 0.5, 0.0]
    """
    rho_t = torch.as_tensor(rho, dtype=torch.float64)
    k = torch.arange(n_freqs, dtype=torch.float64)
    r = (rho_t - k).clamp(0.0, 1.0)
    return (1.0 - torch.cos(r * math.pi)) / 2.0


class PositionalEncoding(nn.Module):
    """gamma(x) of seed 000 eq. 1, with the optional coarse-to-fine window of eqs. 2-3.

    Layout of the output (..., D * (include_input + 2 L)): ``[x, cos(2^0 pi x), sin(2^0 pi x), ...,
    cos(2^{L-1} pi x), sin(2^{L-1} pi x)]`` where each block has the D input coordinates.

    Args:
        n_freqs: number of bands L (10 for positions, 4 for directions in seed 002).
        include_input: prepend x itself.
        in_dim: number of input coordinates D.

    The window starts fully open (``rho = L``); call :meth:`set_progress` to anneal it. ``rho`` is a buffer,
    so it is saved in checkpoints and moves with ``.to(device)``.
    """

    def __init__(self, n_freqs: int, include_input: bool = True, in_dim: int = 3) -> None:
        super().__init__()
        if n_freqs < 0:
            raise ValueError(f"PositionalEncoding: n_freqs must be >= 0, got {n_freqs}")
        self.n_freqs = int(n_freqs)
        self.include_input = bool(include_input)
        self.in_dim = int(in_dim)
        self.register_buffer("rho", torch.tensor(float(self.n_freqs)))

    @property
    def out_dim(self) -> int:
        return self.in_dim * (int(self.include_input) + 2 * self.n_freqs)

    def set_progress(self, rho: float) -> None:
        """Set the coarse-to-fine progress ``rho`` in ``[0, L]`` (``L`` opens every band)."""
        self.rho.fill_(float(rho))

    def weights(self, rho: float | None = None) -> Tensor:
        """(L,) window weights at ``rho`` (default: the current progress)."""
        return c2f_weights(self.rho if rho is None else rho, self.n_freqs)

    def _bands(self, x: Tensor, var: Tensor | None) -> Tensor:
        """(..., L, 2, D) cos/sin of the scaled coordinates, attenuated when a variance is given."""
        # Frequencies built in x's dtype so float64 inputs get a float64 pi.
        freqs = (2.0 ** torch.arange(self.n_freqs, dtype=x.dtype, device=x.device)) * math.pi
        scaled = x[..., None, :] * freqs[:, None]  # (..., L, D)
        bands = torch.stack([torch.cos(scaled), torch.sin(scaled)], dim=-2)  # (..., L, 2, D)
        if var is not None:
            att = torch.exp(-0.5 * var[..., None, :] * (freqs[:, None] ** 2))
            bands = bands * att[..., :, None, :]
        return bands

    def _assemble(self, x: Tensor, bands: Tensor) -> Tensor:
        w = self.weights().to(dtype=x.dtype, device=x.device)
        bands = bands * w[:, None, None]
        flat = bands.reshape(*x.shape[:-1], self.n_freqs * 2 * self.in_dim)
        return torch.cat([x, flat], dim=-1) if self.include_input else flat

    def forward(self, x: Tensor) -> Tensor:
        """x (..., D) -> (..., out_dim); differentiable w.r.t. x."""
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"PositionalEncoding: x must have last dim {self.in_dim}, got shape {tuple(x.shape)}")
        return self._assemble(x, self._bands(x, None))


class IntegratedPositionalEncoding(PositionalEncoding):
    """mip-NeRF's integrated positional encoding of a Gaussian with mean ``mu`` and diagonal covariance ``var``.

    ``E[gamma_k(x)] = [cos(2^k pi mu), sin(2^k pi mu)] * exp(-0.5 * 4^k pi^2 var)``, times the coarse-to-fine
    weight. The identity block (``include_input``) passes the mean. ``var = 0`` (or ``None``) gives exactly
    :class:`PositionalEncoding`. ``mu`` and ``var`` must be in the same (normalised) coordinates.
    """

    def forward(self, mu: Tensor, var: Tensor | None = None) -> Tensor:  # type: ignore[override]
        """mu (..., D), var (..., D) >= 0 or None -> (..., out_dim)."""
        if mu.shape[-1] != self.in_dim:
            raise ValueError(f"IntegratedPositionalEncoding: mu must have last dim {self.in_dim}, got {tuple(mu.shape)}")
        if var is not None and var.shape != mu.shape:
            raise ValueError(f"IntegratedPositionalEncoding: var shape {tuple(var.shape)} != mu shape {tuple(mu.shape)}")
        return self._assemble(mu, self._bands(mu, var))


def pixel_radius(fx: float, fy: float | None = None) -> float:
    """Base radius of mip-NeRF's cone for rays with camera-space ``|z| = 1`` directions.

    A pixel is ``1/fx`` wide on the plane at unit depth; mip-NeRF uses the radius of the disc whose variance
    matches the pixel's square footprint: ``r = (1/f) * 2 / sqrt(12)``, with ``f`` the geometric mean of
    fx and fy. For unit-norm ray directions the footprint grows with distance along the ray the same way to
    first order near the optical axis.
    """
    f = fx if fy is None else math.sqrt(fx * fy)
    if f <= 0:
        raise ValueError(f"pixel_radius: focal length must be > 0, got fx={fx}, fy={fy}")
    return 2.0 / (math.sqrt(12.0) * f)


def conical_frustum_gaussian(
    origins: Tensor, dirs: Tensor, t0: Tensor, t1: Tensor, radius: float | Tensor
) -> tuple[Tensor, Tensor]:
    """Mean and diagonal covariance of the conical frustum between ``t0`` and ``t1`` (mip-NeRF).

    The cone has apex ``o``, axis ``d`` and radius ``radius * t`` at distance parameter ``t``. With
    ``tm = (t0 + t1)/2`` and ``th = (t1 - t0)/2``, the first two moments of the uniform frustum are::

        mean_t = tm + 2 tm th^2 / (3 tm^2 + th^2)
        var_t  = th^2 / 3 - (4/15) th^4 (12 tm^2 - th^2) / (3 tm^2 + th^2)^2
        var_r  = radius^2 (tm^2 / 4 + (5/12) th^2 - (4/15) th^4 / (3 tm^2 + th^2))

    and in world coordinates ``mean = o + mean_t d``, ``cov_diag = var_t d^2 + var_r (1 - d^2 / |d|^2)``.

    Args:
        origins: (..., 3) ray origins (broadcast against the samples' leading dims).
        dirs: (..., 3) ray directions (need not be unit; ``t`` is in units of ``|d|``).
        t0, t1: (..., S) interval ends along each ray, ``t1 >= t0 >= 0``.
        radius: cone radius at ``t = 1`` (see :func:`pixel_radius`), a float or (..., 1) tensor.

    Returns:
        mean (..., S, 3), cov_diag (..., S, 3); differentiable w.r.t. every input.
    """
    tm = (t0 + t1) / 2
    th = (t1 - t0) / 2
    tm2, th2 = tm * tm, th * th
    denom = 3 * tm2 + th2
    # denom is 0 only for t0 = t1 = 0 (an empty interval at the apex); eps keeps it finite there.
    denom = denom.clamp_min(torch.finfo(tm.dtype).eps)
    mean_t = tm + 2 * tm * th2 / denom
    var_t = th2 / 3 - (4.0 / 15.0) * th2 * th2 * (12 * tm2 - th2) / (denom * denom)
    r = torch.as_tensor(radius, dtype=tm.dtype, device=tm.device)
    var_r = r * r * (tm2 / 4 + (5.0 / 12.0) * th2 - (4.0 / 15.0) * th2 * th2 / denom)
    d = dirs[..., None, :]
    mean = origins[..., None, :] + mean_t[..., None] * d
    d2 = d * d
    # |d|^2 > 0 for any real ray; the eps only guards a degenerate zero direction.
    dn2 = d2.sum(-1, keepdim=True).clamp_min(torch.finfo(d.dtype).eps)
    cov = var_t[..., None] * d2 + var_r[..., None] * (1 - d2 / dn2)
    return mean, cov


# Real spherical-harmonic constants (orthonormal basis, degrees 0..3).
_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


class SphericalHarmonics(nn.Module):
    """Real spherical harmonics of a unit direction up to ``degree - 1`` (``degree**2`` outputs, degree 1..4).

    Low-order SH is the usual cheap view-direction encoding of grid fields (instant-ngp uses degree 4,
    16 coefficients). Input directions should be unit; they are normalised here (eps-guarded).
    """

    def __init__(self, degree: int = 4) -> None:
        super().__init__()
        if degree not in (1, 2, 3, 4):
            raise ValueError(f"SphericalHarmonics: degree must be 1..4, got {degree}")
        self.degree = degree

    @property
    def out_dim(self) -> int:
        return self.degree**2

    def forward(self, d: Tensor) -> Tensor:
        """d (..., 3) -> (..., degree^2)."""
        if d.shape[-1] != 3:
            raise ValueError(f"SphericalHarmonics: d must be (..., 3), got {tuple(d.shape)}")
        return real_sh(d, self.degree)


def real_sh_constants() -> tuple[float, ...]:
    """The 14 constants :func:`real_sh` scales its polynomials by (degree 0, 1, the 5 of 2, the 7 of 3), for
    kernels that compute the same encoding (``csrc/mlp.cpp``)."""
    return (_C0, _C1, *_C2, *_C3)


def real_sh(d: Tensor, degree: int) -> Tensor:
    """:class:`SphericalHarmonics` as a plain function of ``d`` (..., 3) (no checks: ``torch.compile`` traces it)."""
    d = d / torch.linalg.norm(d, dim=-1, keepdim=True).clamp_min(torch.finfo(d.dtype).eps)
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, _C0)]
    if degree > 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree > 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [
            _C2[0] * xy,
            _C2[1] * yz,
            _C2[2] * (2 * zz - xx - yy),
            _C2[3] * xz,
            _C2[4] * (xx - yy),
        ]
    if degree > 3:
        out += [
            _C3[0] * y * (3 * xx - yy),
            _C3[1] * xy * z,
            _C3[2] * y * (4 * zz - xx - yy),
            _C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            _C3[4] * x * (4 * zz - xx - yy),
            _C3[5] * z * (xx - yy),
            _C3[6] * x * (xx - 3 * yy),
        ]
    return torch.stack(out, dim=-1)


def aabb_normalize(x: Tensor, aabb: Tensor) -> tuple[Tensor, Tensor]:
    """Map object-space points (..., 3) to ``[-1, 1]^3`` of the box ``aabb`` (2, 3) = [min, max].

    Returns:
        xn (..., 3) (not clamped; points outside the box fall outside [-1, 1]) and ``inside`` (...,) bool.
    """
    lo, hi = aabb[0].to(x.dtype), aabb[1].to(x.dtype)
    xn = (x - lo) / (hi - lo) * 2 - 1
    inside = ((xn >= -1) & (xn <= 1)).all(dim=-1)
    return xn, inside


def check_aabb(aabb: Tensor | list | tuple, who: str) -> Tensor:
    """Validate and return an AABB as a float32 (2, 3) tensor [min, max] with max > min on every axis."""
    t = torch.as_tensor(aabb, dtype=torch.float32).detach().clone()
    if t.shape != (2, 3):
        raise ValueError(f"{who}: aabb must be (2, 3) [min, max], got shape {tuple(t.shape)}")
    if not bool((t[1] > t[0]).all()):
        raise ValueError(f"{who}: aabb max must exceed min on every axis, got {t.tolist()}")
    return t
