"""The fast field: a multi-resolution feature grid (dense, or hashed where a level is too fine) + tiny MLPs.

Encoding (instant-ngp's layout, used dense by default): ``n_levels`` grids with resolutions growing
geometrically from ``base_res`` to ``finest_res`` cells per axis over the object's AABB; each grid vertex
stores ``n_features`` learnable values. A point is mapped to ``u in [0, 1]^3`` of the box, each level
interpolates its 8 surrounding vertices trilinearly, and the levels' features are concatenated
(N, n_levels * n_features). A level whose ``(res + 1)^3`` vertices fit in ``2^log2_table_size`` entries is
stored densely (index ``i + j (R+1) + k (R+1)^2``); a finer one is hashed (instant-ngp's spatial hash, XOR of
coordinates times the primes 1, 2654435761, 805459861, modulo the table size). For a small bounded object a
dense grid of modest resolution fits in memory and avoids hash collisions; both layouts run in the same
kernels.

Two implementations of the lookup, which must agree in values and gradients (tests/test_fields.py):

* ``"torch"``: gathers and weighted sums in plain PyTorch (autograd gives gradients w.r.t. the table and
  the points);
* ``"cpp"``: a fused C++ kernel (``codesign/fields/csrc/grid.cpp``, compiled on first use by
  :mod:`codesign.extensions`) that loops over points in parallel and accumulates the table's gradient with
  atomic adds; it also gives the points' gradient (pose refinement needs it). CPU tensors only.
* ``"auto"`` (default): ``"cpp"`` on CPU when the extension compiled, else ``"torch"`` (with one warning).

Why this field (measured on the 2-core dev machine, shared and heavily loaded, so see
``benchmarks/bench_fields.py`` for the numbers and their noise): a pure-PyTorch lookup spends most of its time
in gather/scatter-add autograd ops (~20k samples/s); the fused kernel's forward and backward move bytes at
or above the rate of a plain ``index_select`` / ``index_add_`` of the same rows, so the lookup sits at the
memory-bound limit and the tiny MLPs dominate. Dense beats hashed at equal resolution (no hash arithmetic,
neighbouring vertices share cache lines), and 8 levels x 2 features (16..128, 7.3M parameters) fitted a
test object as well as 8 x 4 in the same steps while each Adam step over the table costs half as much.
The default finest resolution suits a ~0.1 m object seen at ~1 mm per pixel; use
:func:`finest_grid_resolution` to set it from the views.

Field heads: density MLP ``enc -> hidden -> (1 + geo_feat_dim)`` whose first output is the raw density
(bounded activation, truncated exp by default, see :mod:`codesign.fields.activation`), and a colour MLP
``[geo_feat, SH(d)] -> hidden -> hidden -> 3`` (sigmoid) with degree-4 real spherical harmonics of the view
direction. Density is 0 outside the AABB.

The grid's layout is a :class:`GridSpec`, the tiny MLPs' a :class:`GridMLPSpec` (frozen settings, validated when made).

Example:
    >>> f = GridField(aabb=[[-0.1] * 3, [0.1] * 3], grid=GridSpec(n_levels=4, finest_res=32, backend="torch"))
    >>> sigma, rgb = f(torch.zeros(5, 3), torch.tensor([[0.0, 0.0, 1.0]]).expand(5, 3))
    >>> sigma.shape, rgb.shape
    (torch.Size([5]), torch.Size([5, 3]))
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal, assert_never

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from codesign.fields.activation import DensityActivation, density_activation
from codesign.fields.encoding import SphericalHarmonics, check_aabb
from codesign.fields.kernels import KERNELS, PRECISIONS, MlpKernel, MlpPrecision, colour_head, mlp_head
from codesign.render.contraction import CONTRACTIONS, Contraction, contract

__all__ = ["GridEncoding", "GridField", "GridMLPSpec", "GridSpec", "HASH_PRIMES", "finest_grid_resolution",
           "grid_lookup_torch"]

Backend = Literal["auto", "cpp", "torch"]
BACKENDS: tuple[Backend, ...] = ("auto", "cpp", "torch")

# instant-ngp's spatial hash of a vertex (i, j, k): (i * P0) ^ (j * P1) ^ (k * P2), modulo the level's table size.
HASH_PRIMES = (1, 2654435761, 805459861)

INIT_SCALE = 1e-4
"""Grid tables start uniform in ``[-INIT_SCALE, INIT_SCALE]``."""


def finest_grid_resolution(
    aabb: Tensor | list | tuple,
    fx: float,
    distance: float,
    *,
    oversample: float = 1.0,
    max_res: int = 2048,
) -> int:
    """Finest grid resolution (cells per axis) the views can support: one cell per finest pixel footprint.

    A pixel of a pinhole camera with focal length ``fx`` (pixels) covers ``distance / fx`` metres on a surface
    ``distance`` metres away (facing the camera). Detail finer than that footprint is never observed, so a
    finer grid only adds parameters the data cannot constrain ("field capacity follows the data"). With the
    box's longest side ``E``: ``res = ceil(oversample * E * fx / distance)``, clamped to ``[1, max_res]``.
    Use the *closest* camera-to-surface distance and the largest focal length over the training views.

    Example:
        >>> finest_grid_resolution([[-0.05] * 3, [0.05] * 3], fx=500.0, distance=0.5)
        100
    """
    box = check_aabb(aabb, "finest_grid_resolution")
    if fx <= 0 or distance <= 0 or oversample <= 0:
        raise ValueError(
            f"finest_grid_resolution: fx, distance and oversample must be > 0, got {fx}, {distance}, {oversample}"
        )
    extent = float((box[1] - box[0]).max())
    footprint = distance / fx
    cells = oversample * extent / footprint
    # The relative slack keeps float32 box sizes (0.1 -> 0.10000000149) from rounding up a whole cell.
    return int(min(max(math.ceil(cells * (1 - 1e-6)), 1), max_res))


def _level_layout(
    n_levels: int, base_res: int, finest_res: int, log2_table_size: int | None
) -> tuple[list[int], list[int], list[bool]]:
    """Per level: resolution (cells per axis), table size (entries), hashed flag."""
    if n_levels == 1:
        res = [int(finest_res)]
    else:
        b = math.exp((math.log(finest_res) - math.log(base_res)) / (n_levels - 1))
        res = [int(math.floor(base_res * b**lv + 1e-6)) for lv in range(n_levels)]
    sizes, hashed = [], []
    for r in res:
        dense = (r + 1) ** 3
        if log2_table_size is None or dense <= 2**log2_table_size:
            sizes.append(dense)
            hashed.append(False)
        else:
            sizes.append(2**log2_table_size)
            hashed.append(True)
    return res, sizes, hashed


def grid_lookup_torch(
    u: Tensor, table: Tensor, offsets: Tensor, res: Tensor, hashed: Tensor, sizes: Tensor
) -> Tensor:
    """Pure-PyTorch trilinear multi-level lookup (the reference the C++ kernel must match).

    Args:
        u: (N, 3) points in [0, 1]^3 (the caller clamps).
        table: (T, F) all levels' vertex features, level ``l`` at rows ``offsets[l] : offsets[l] + sizes[l]``.
        offsets, res, sizes: (L,) int64 per-level row offset, resolution and table size.
        hashed: (L,) bool, hashed (else dense) indexing.

    Returns:
        (N, L * F) features, level-major; differentiable w.r.t. ``u`` and ``table``.
    """
    outs = []
    corners = torch.tensor(
        [[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=torch.long, device=u.device
    )  # (8, 3)
    for lv in range(int(res.shape[0])):
        r = int(res[lv])
        pos = u * r
        # NaN points go to cell 0 (as in the C++ kernel) so a bad input never indexes out of range.
        i0 = torch.floor(pos).nan_to_num(0.0).clamp(0, r - 1)
        frac = pos - i0  # gradient w.r.t. u flows through pos
        i0 = i0.long()
        idx3 = i0[:, None, :] + corners[None]  # (N, 8, 3)
        if bool(hashed[lv]):
            h = (idx3[..., 0] * HASH_PRIMES[0]) ^ (idx3[..., 1] * HASH_PRIMES[1]) ^ (idx3[..., 2] * HASH_PRIMES[2])
            idx = h % int(sizes[lv])
        else:
            r1 = r + 1
            idx = idx3[..., 0] + idx3[..., 1] * r1 + idx3[..., 2] * (r1 * r1)
        idx = idx + int(offsets[lv])
        cf = corners.to(u.dtype)  # (8, 3)
        w = torch.where(cf[None] > 0, frac[:, None, :], 1 - frac[:, None, :]).prod(-1)  # (N, 8)
        feats = table[idx.reshape(-1)].reshape(idx.shape[0], 8, -1)  # (N, 8, F)
        outs.append((w[..., None] * feats).sum(1))
    return torch.cat(outs, dim=-1)


class _GridLookupCpp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u, table, offsets, res, hashed, sizes):  # noqa: D401
        from codesign.extensions import load_grid_ext

        ext = load_grid_ext()
        out = ext.forward(u.contiguous(), table.contiguous(), offsets, res, hashed, sizes)
        ctx.save_for_backward(u, table, offsets, res, hashed, sizes)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        from codesign.extensions import load_grid_ext

        u, table, offsets, res, hashed, sizes = ctx.saved_tensors
        ext = load_grid_ext()
        need_u = ctx.needs_input_grad[0]
        g_table, g_u = ext.backward(
            grad_out.contiguous(), u.contiguous(), table.contiguous(), offsets, res, hashed, sizes, bool(need_u)
        )
        return (g_u if need_u else None), (g_table if ctx.needs_input_grad[1] else None), None, None, None, None


class GridEncoding(nn.Module):
    """Multi-resolution dense/hashed feature grid over ``[0, 1]^3`` (see the module docstring).

    Args:
        n_levels: number of resolutions L.
        n_features: features per vertex per level F.
        base_res: coarsest resolution (cells per axis).
        finest_res: finest resolution (see :func:`finest_grid_resolution`).
        log2_table_size: levels with more than ``2^log2_table_size`` vertices are hashed; ``None``: all dense.
        init_scale: table initialised uniform in ``[-init_scale, init_scale]``.
        backend: ``"auto"``, ``"cpp"`` or ``"torch"``.
        levels: ``(first, stop)``: hold only these levels of the ``n_levels`` layout (default: all). A field
            whose finer levels feed colour alone keeps them in an encoding (and a parameter) of their own, so
            a lookup of the coarse levels neither touches nor zero-fills the fine levels' gradient.

    Attributes:
        n_levels: the levels held; ``first_level``, ``total_levels``: where they sit in the whole layout.
    """

    def __init__(
        self,
        *,
        n_levels: int = 8,
        n_features: int = 2,
        base_res: int = 16,
        finest_res: int = 128,
        log2_table_size: int | None = 22,
        init_scale: float = INIT_SCALE,
        backend: Backend = "auto",
        levels: tuple[int, int] | None = None,
    ) -> None:
        super().__init__()
        GridSpec(n_levels, n_features, base_res, finest_res, log2_table_size, backend)  # validates the layout
        res, sizes, hashed = _level_layout(n_levels, base_res, finest_res, log2_table_size)
        first, stop = (0, n_levels) if levels is None else (int(levels[0]), int(levels[1]))
        if not 0 <= first < stop <= n_levels:
            raise ValueError(f"GridEncoding: levels must be (first, stop) with 0 <= first < stop <= {n_levels}, got {levels}")
        res, sizes, hashed = res[first:stop], sizes[first:stop], hashed[first:stop]
        offsets = [0]
        for s in sizes[:-1]:
            offsets.append(offsets[-1] + s)
        self.first_level, self.total_levels = first, n_levels
        self.n_levels, self.n_features = stop - first, n_features
        self.register_buffer("res", torch.tensor(res, dtype=torch.long), persistent=False)
        self.register_buffer("sizes", torch.tensor(sizes, dtype=torch.long), persistent=False)
        self.register_buffer("offsets", torch.tensor(offsets, dtype=torch.long), persistent=False)
        self.register_buffer("hashed", torch.tensor(hashed, dtype=torch.bool), persistent=False)
        self.table = nn.Parameter(torch.empty(sum(sizes), n_features).uniform_(-init_scale, init_scale))
        self.backend: Backend = backend

    @property
    def out_dim(self) -> int:
        return self.n_levels * self.n_features

    def resolved_backend(self, u: Tensor) -> Literal["cpp", "torch"]:
        """The implementation a call with ``u`` uses."""
        if self.backend == "torch":
            return "torch"
        elif self.backend in ("cpp", "auto"):
            if u.device.type != "cpu":
                if self.backend == "cpp":
                    raise ValueError(f"GridEncoding: backend='cpp' needs CPU tensors, got device {u.device}")
                return "torch"
            from codesign.extensions import load_grid_ext

            if load_grid_ext() is None:
                if self.backend == "cpp":
                    raise RuntimeError("GridEncoding: backend='cpp' but the C++ extension failed to compile")
                return "torch"
            return "cpp"
        else:
            assert_never(self.backend)

    def forward(self, u: Tensor) -> Tensor:
        """u (N, 3) in [0, 1]^3 (clamped here) -> (N, n_levels * n_features)."""
        if u.dim() != 2 or u.shape[-1] != 3:
            raise ValueError(f"GridEncoding: u must be (N, 3), got shape {tuple(u.shape)}")
        u = u.clamp(0.0, 1.0).to(self.table.dtype)
        args = (self.table, self.offsets, self.res, self.hashed, self.sizes)
        if self.resolved_backend(u) == "cpp":
            return _GridLookupCpp.apply(u, *args)
        return grid_lookup_torch(u, *args)


@dataclass(frozen=True)
class GridSpec:
    """The multi-resolution grid of a :class:`GridField`: the keywords of its :class:`GridEncoding` (the defaults
    are the fast field's: dense 8 levels x 2 features, 16..128 cells per axis)."""

    n_levels: int = 8
    """Number of resolutions L."""
    n_features: int = 2
    """Features per vertex per level F."""
    base_res: int = 16
    """Coarsest resolution (cells per axis)."""
    finest_res: int = 128
    """Finest resolution (see :func:`finest_grid_resolution`)."""
    log2_table_size: int | None = 22
    """Levels with more than ``2^log2_table_size`` vertices are hashed; ``None``: all dense."""
    backend: Backend = "auto"
    """The lookup's implementation: ``"auto"``, ``"cpp"`` or ``"torch"`` (module doc)."""

    def __post_init__(self) -> None:
        if self.n_levels < 1 or self.n_features < 1 or self.base_res < 1 or self.finest_res < self.base_res:
            raise ValueError(
                f"GridEncoding: need n_levels, n_features, base_res >= 1 and finest_res >= base_res, got "
                f"{self.n_levels}, {self.n_features}, {self.base_res}, {self.finest_res}"
            )
        if self.log2_table_size is not None and self.log2_table_size < 0:
            raise ValueError(f"GridSpec: log2_table_size must be >= 0 or None, got {self.log2_table_size}")
        if self.backend not in BACKENDS:
            raise ValueError(f"GridSpec: backend must be one of {BACKENDS}, got {self.backend!r}")


@dataclass(frozen=True)
class GridMLPSpec:
    """The tiny density and colour MLPs of a :class:`GridField`."""

    hidden: int = 64
    """Width of the tiny MLPs."""
    geo_feat_dim: int = 15
    """Geometry feature passed from the density MLP to the colour MLP."""
    mlp_precision: MlpPrecision = "float32"
    """``"float32"`` or ``"bfloat16"`` (the MLPs' GEMMs only, as instant-ngp runs its MLPs in half precision; the
    grid, the activations and the outputs stay float32). Uses AMX/AVX512-BF16 matmuls on CPUs that have them.
    The field's ``mlp_precision`` attribute starts here (training may change it)."""
    mlp_kernel: MlpKernel = "eager"
    """``"eager"``, ``"compiled"`` (``torch.compile`` of each MLP head while training) or ``"fused"`` (the C++
    kernel of ``csrc/mlp.cpp``, float32 on CPU; elsewhere eager); see :mod:`codesign.fields.kernels`, whose
    :func:`~codesign.fields.kernels.choose_mlp_kernel` picks kernel and precision by measurement on the machine.
    The field's ``mlp_kernel`` attribute starts here (training may change it)."""

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.geo_feat_dim < 0:
            raise ValueError(
                f"GridField: need hidden >= 1 and geo_feat_dim >= 0, got {self.hidden}, {self.geo_feat_dim}")
        if self.mlp_precision not in PRECISIONS:
            raise ValueError(f"GridField: mlp_precision must be one of {PRECISIONS}, got {self.mlp_precision!r}")
        if self.mlp_kernel not in KERNELS:
            raise ValueError(f"GridField: mlp_kernel must be one of {KERNELS}, got {self.mlp_kernel!r}")
        if self.mlp_kernel == "fused" and self.mlp_precision != "float32":
            raise ValueError("GridField: the fused MLP kernel runs float32 only: set mlp_precision='float32'")


class GridField(nn.Module):
    """Fast field ``(x, d) -> (sigma, rgb)``: :class:`GridEncoding` + tiny density and colour MLPs.

    Args:
        aabb: (2, 3) object box [min, max] in metres.
        grid: the multi-resolution grid (:class:`GridSpec`, the keywords of :class:`GridEncoding`).
        mlp: the tiny MLPs (:class:`GridMLPSpec`: width 64, geometry feature 15, eager float32).
        sh_degree: view-direction encoding, real SH with ``sh_degree**2`` coefficients (4 -> 16).
        density_act: ``"trunc_exp"`` (default) or ``"softplus"``.
        density_levels: how many of the coarsest levels feed the density MLP (``None``: all). The finer levels
            then feed the colour MLP only: geometry stays smooth at the scale of the coarse grid while colour keeps
            the finest detail. Silhouettes are what a held-out view punishes most (a pixel whose centre lands
            on the wrong side of the boundary costs a whole background-vs-object error) and fine density levels
            fit training silhouettes with sub-pixel wiggles that do not generalise: on the default scene (1300
            steps) 4 of 8 levels raised held-out object PSNR from 25.9 to 26.5 dB.
        contraction: ``None`` (the object's field: the grid tiles ``aabb``, density 0 outside it) or ``"linf"``:
            a whole, unbounded scene (:mod:`codesign.render.contraction`): points are contracted by ``aabb``
            first and the grid tiles the contracted cube ``[-2, 2]^3`` (the box is its middle half per axis, so
            ``grid.finest_res`` counts cells over twice the box); the density is defined everywhere, still per box
            length (``aabb``'s longest side).
    """

    def __init__(
        self,
        *,
        aabb: Tensor | list | tuple,
        grid: GridSpec = GridSpec(),
        mlp: GridMLPSpec = GridMLPSpec(),
        sh_degree: int = 4,
        density_act: DensityActivation = "trunc_exp",
        density_levels: int | None = None,
        contraction: Contraction | None = None,
    ) -> None:
        super().__init__()
        self.register_buffer("aabb", check_aabb(aabb, "GridField"))
        if contraction is not None and contraction not in CONTRACTIONS:
            raise ValueError(f"GridField: contraction must be None or one of {CONTRACTIONS}, got {contraction!r}")
        self.contraction: Contraction | None = contraction
        if not isinstance(grid, GridSpec) or not isinstance(mlp, GridMLPSpec):
            raise TypeError(f"GridField: grid must be a GridSpec and mlp a GridMLPSpec, got {type(grid).__name__}, "
                            f"{type(mlp).__name__}")
        n_levels = grid.n_levels
        if density_levels is not None and not 1 <= int(density_levels) <= n_levels:
            raise ValueError(f"GridField: density_levels must be in 1..n_levels={n_levels} (or None), got {density_levels}")
        # Densities are per box length, not per metre: σ = act(h) / E with E the box's longest side. With metre
        # units an 8 cm object starts almost transparent (optical depth ~0.1 at σ ~ 1) and geometry gradients
        # are tiny; per box length the initial optical depth is ~1 whatever the object's size.
        self.register_buffer("density_scale", 1.0 / (self.aabb[1] - self.aabb[0]).max())
        self.mlp_precision: str = mlp.mlp_precision
        self.mlp_kernel: str = mlp.mlp_kernel
        self.density_levels = n_levels if density_levels is None else int(density_levels)
        k = self.density_levels
        rng = torch.get_rng_state()
        self.encoding = GridEncoding(**asdict(grid), levels=(0, k))  # the levels the density (and colour) sees
        self.encoding_fine = GridEncoding(**asdict(grid), levels=(k, n_levels)) if k < n_levels else None  # colour only
        if self.encoding_fine is not None:  # one draw over all levels: the same start as a single table
            torch.set_rng_state(rng)
            with torch.no_grad():
                rows = self.encoding.table.shape[0]
                full = torch.empty(rows + self.encoding_fine.table.shape[0], grid.n_features)
                full.uniform_(-INIT_SCALE, INIT_SCALE)
                self.encoding.table.copy_(full[:rows])
                self.encoding_fine.table.copy_(full[rows:])
            self._register_load_state_dict_pre_hook(self._split_single_table)
        self.sh = SphericalHarmonics(sh_degree)
        self.density_act: DensityActivation = density_act
        hidden, geo_feat_dim = mlp.hidden, mlp.geo_feat_dim
        self.geo_feat_dim = geo_feat_dim
        fine_dim = 0 if self.encoding_fine is None else self.encoding_fine.out_dim  # passed to colour only
        self.density_net = nn.Sequential(
            nn.Linear(self.encoding.out_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 1 + geo_feat_dim)
        )
        self.color_net = nn.Sequential(
            nn.Linear(geo_feat_dim + fine_dim + self.sh.out_dim, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, 3),
        )

    @property
    def grid_features(self) -> int:
        """Grid features per point over all levels (density levels first)."""
        return self.encoding.out_dim + (0 if self.encoding_fine is None else self.encoding_fine.out_dim)

    def _split_single_table(self, state_dict, prefix, *args) -> None:
        """Checkpoints written before the fine levels had a table of their own hold all levels in one."""
        key, fine_key = prefix + "encoding.table", prefix + "encoding_fine.table"
        rows = self.encoding.table.shape[0]
        if key in state_dict and fine_key not in state_dict and state_dict[key].shape[0] > rows:
            full = state_dict.pop(key)
            state_dict[key], state_dict[fine_key] = full[:rows], full[rows:]

    def _check(self, t: Tensor, name: str) -> None:
        if t.dim() != 2 or t.shape[-1] != 3:
            raise ValueError(f"GridField: {name} must be (N, 3), got shape {tuple(t.shape)}")

    def _unit(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x in the grid's unit cube (N, 3) and whether each point is inside the box (N,)."""
        if self.contraction is None:
            lo, hi = self.aabb[0].to(x.dtype), self.aabb[1].to(x.dtype)
            u = (x - lo) / (hi - lo)
            return u, ((u >= 0) & (u <= 1)).all(dim=-1)
        u = (contract(x, self.aabb) + 2.0) / 4.0  # the whole scene: contracted into [-2, 2]^3, which the grid tiles
        return u, torch.ones(u.shape[0], dtype=torch.bool, device=u.device)

    def feature(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """sigma (N,) >= 0 (0 outside the AABB unless contracted) and the density MLP's geometry feature
        (N, geo_feat_dim) at x (N, 3), which :meth:`rgb` takes.

        Only the ``density_levels`` coarsest grid levels are looked up here: the finer ones feed colour alone,
        so :meth:`rgb` looks them up for the points it is asked about (a renderer asks for colour only where
        the compositing weight matters, and occupancy updates never do).
        """
        self._check(x, "x")
        u, inside = self._unit(x)
        raw, feat = self.density_head(self.encoding(u))
        sigma = density_activation(raw, self.density_act) * self.density_scale.to(raw.dtype) * inside.to(raw.dtype)
        return sigma, feat

    def density_head(self, enc: Tensor) -> tuple[Tensor, Tensor]:
        """The density MLP on the ``density_levels`` coarsest levels' features ``enc`` (N, density_levels * F):
        raw density (N,) (before the activation) and the geometry feature (N, geo_feat_dim)."""
        raw, geo = mlp_head(self.density_net, enc, kernel=self.mlp_kernel, precision=self.mlp_precision,
                            training=self.training, blocks=(1, self.geo_feat_dim))
        return raw.squeeze(1), geo

    def colour_head(self, geo: Tensor, fine: Tensor | None, d: Tensor) -> Tensor:
        """The colour MLP on the geometry feature, the finer levels' features (``None`` when every level feeds
        the density) and the directions' SH encoding: rgb (N, 3) in (0, 1)."""
        parts = [geo] if fine is None else [geo, fine]
        return colour_head(self.color_net, parts, d, self.sh.degree, kernel=self.mlp_kernel,
                           precision=self.mlp_precision, training=self.training)

    def density(self, x: Tensor) -> Tensor:
        """sigma (N,) >= 0 at x (N, 3); 0 outside the AABB."""
        return self.feature(x)[0]

    def rgb(self, x: Tensor, d: Tensor, features: Tensor) -> Tensor:
        """rgb (N, 3) in (0, 1) at x (N, 3) seen from directions d (N, 3), from :meth:`feature`'s geometry
        feature at the same points."""
        self._check(d, "d")
        fine = None
        if self.encoding_fine is not None:
            self._check(x, "x")
            fine = self.encoding_fine(self._unit(x)[0])
        return self.colour_head(features, fine, d)

    def forward(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        """x (N, 3) object-space metres, d (N, 3) unit -> sigma (N,) >= 0, rgb (N, 3) in (0, 1)."""
        if d.shape != x.shape:
            raise ValueError(f"GridField: d shape {tuple(d.shape)} must match x shape {tuple(x.shape)}")
        sigma, feat = self.feature(x)
        return sigma, self.rgb(x, d, feat)
