"""Fields: contract (shapes, sigma >= 0, rgb in [0, 1], AABB handling), NerfMLP options, grid lookup's two
implementations (values and gradients), float64 gradcheck of the pure path, capacity helper."""

from __future__ import annotations

import pytest
import torch

from codesign.fields import (GridEncoding, GridField, GridMLPSpec, GridSpec, NerfEncoding, NerfLayers, NerfMLP,
                             finest_grid_resolution, trunc_exp)
from codesign.extensions import grid_ext_error, load_grid_ext
from codesign.fields.grid import grid_lookup_torch

AABB = torch.tensor([[-0.05, -0.04, -0.06], [0.05, 0.04, 0.06]])


def _inputs(n: int, dtype=torch.float32, margin: float = 0.3) -> tuple[torch.Tensor, torch.Tensor]:
    """Points in the AABB grown by ``margin`` of its size (some fall outside) and unit directions."""
    lo, hi = AABB[0].to(dtype), AABB[1].to(dtype)
    size = hi - lo
    x = lo - margin * size + (1 + 2 * margin) * size * torch.rand(n, 3, dtype=dtype)
    d = torch.nn.functional.normalize(torch.randn(n, 3, dtype=dtype), dim=-1)
    return x, d


def _outside(x: torch.Tensor) -> torch.Tensor:
    return ((x < AABB[0].to(x.dtype)) | (x > AABB[1].to(x.dtype))).any(-1)


def _small_grid(backend="auto") -> GridField:
    return GridField(aabb=AABB, grid=GridSpec(n_levels=3, n_features=2, base_res=4, finest_res=16, backend=backend),
                     mlp=GridMLPSpec(hidden=16))


def _fields():
    return {
        "grid": _small_grid(backend="torch"),
        "grid_auto": _small_grid(),
        "mlp": NerfMLP(aabb=AABB, layers=NerfLayers(n_layers=4, width=32, skips=(1,), feature_dim=32, color_width=16)),
    }


@pytest.mark.parametrize("name", ["grid", "grid_auto", "mlp"])
def test_field_contract(name, dtype):
    field = _fields()[name].to(dtype)
    x, d = _inputs(300, dtype)
    sigma, rgb = field(x, d)
    assert sigma.shape == (300,) and rgb.shape == (300, 3)
    assert sigma.dtype == dtype and rgb.dtype == dtype
    assert torch.all(sigma >= 0) and torch.all((rgb >= 0) & (rgb <= 1))
    assert torch.all(sigma[_outside(x)] == 0), "density must vanish outside the AABB"
    torch.testing.assert_close(field.density(x), sigma)
    s2, feat = field.feature(x)
    torch.testing.assert_close(field.rgb(x, d, feat), rgb)
    assert tuple(field.aabb.shape) == (2, 3)
    (sigma.sum() + rgb.sum()).backward()
    grads = [p.grad for p in field.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_far_outside_points_do_not_index_out_of_range():
    field = _small_grid()
    x = torch.tensor([[1e3, -1e3, 0.0], [float("1e30"), 0.0, 0.0], [-0.05, -0.04, -0.06], [0.05, 0.04, 0.06]])
    d = torch.nn.functional.normalize(torch.ones(4, 3), dim=-1)
    sigma, rgb = field(x, d)
    assert sigma[:2].eq(0).all() and torch.isfinite(rgb).all()
    assert torch.all(sigma[2:] > 0)  # the box's corners are inside (closed box)


@pytest.mark.parametrize("backend", ["torch", "auto"])
def test_nan_points_never_index_out_of_range(backend):
    enc = GridEncoding(n_levels=2, n_features=2, base_res=2, finest_res=5, log2_table_size=5, backend=backend)
    u = torch.tensor([[float("nan"), 0.5, 0.5], [0.2, 0.3, 0.4]])
    y = enc(u)
    assert y.shape == (2, 4) and torch.isfinite(y[1]).all()


@pytest.mark.parametrize("hashed", [False, True], ids=["dense", "hashed"])
def test_gradcheck_pure_lookup_float64(hashed):
    enc = GridEncoding(n_levels=2, n_features=2, base_res=2, finest_res=5, log2_table_size=5 if hashed else None)
    assert bool(enc.hashed.any()) == hashed
    table = torch.randn_like(enc.table, dtype=torch.float64).requires_grad_(True)
    # Keep points away from cell faces, where trilinear interpolation has kinks.
    u = (torch.rand(6, 3, dtype=torch.float64) * 0.8 + 0.1).requires_grad_(True)
    args = (enc.offsets, enc.res, enc.hashed, enc.sizes)
    assert torch.autograd.gradcheck(lambda uu, tt: grid_lookup_torch(uu, tt, *args), (u, table))


def _ext_or_skip():
    if load_grid_ext() is None:
        pytest.skip(f"C++ grid extension unavailable: {grid_ext_error()}")


@pytest.mark.parametrize("hashed", [False, True], ids=["dense", "hashed"])
@pytest.mark.parametrize("n_features", [2, 3, 4])
def test_cpp_matches_torch_values_and_gradients(dtype, hashed, n_features):
    """Measured max abs differences (1000 points, resolution up to 40, N(0,1) table): values 0 (f32) / 9e-16
    (f64); table gradient 0 (same summation order per level); point gradient 9e-5 (f32) / 1e-13 (f64) on
    gradients of size ~4e2 (they carry a factor of the resolution)."""
    _ext_or_skip()
    enc = GridEncoding(
        n_levels=4, n_features=n_features, base_res=4, finest_res=40, log2_table_size=12 if hashed else None
    ).to(dtype)
    assert bool(enc.hashed.any()) == hashed
    with torch.no_grad():
        enc.table.normal_()
    # Include the cube's faces and corners exactly (u = 0 and u = 1) and many random points.
    u = torch.cat([torch.rand(1000, 3, dtype=dtype), torch.tensor([[0, 0, 0], [1, 1, 1], [1, 0, 0.5]], dtype=dtype)])
    u.requires_grad_(True)
    outs, grads = [], []
    for backend in ("torch", "cpp"):
        enc.backend = backend
        assert enc.resolved_backend(u) == backend
        y = enc(u)
        g = torch.randn(y.shape, dtype=dtype, generator=torch.Generator().manual_seed(5))
        gu, gt = torch.autograd.grad(y, (u, enc.table), g)
        outs.append(y.detach())
        grads.append((gu, gt))
    tol = {torch.float64: (1e-12, 1e-10), torch.float32: (1e-5, 1e-4)}[dtype]
    torch.testing.assert_close(outs[1], outs[0], atol=tol[0], rtol=tol[1])
    torch.testing.assert_close(grads[1][1], grads[0][1], atol=tol[0] * 10, rtol=tol[1])
    scale = float(enc.res.max())  # d/du carries a factor of the resolution
    torch.testing.assert_close(grads[1][0], grads[0][0], atol=tol[0] * 10 * scale, rtol=tol[1])


def test_cpp_field_matches_torch_field_end_to_end():
    _ext_or_skip()
    torch.manual_seed(3)
    a = _small_grid(backend="torch").double()
    b = _small_grid(backend="cpp").double()
    b.load_state_dict(a.state_dict())
    with torch.no_grad():
        a.encoding.table.normal_(std=0.5)
        b.encoding.table.copy_(a.encoding.table)
    x, d = _inputs(400, torch.float64)
    x.requires_grad_(True)
    la = sum(t.sum() for t in a(x, d))
    ga = torch.autograd.grad(la, [x, *a.parameters()])
    lb = sum(t.sum() for t in b(x, d))
    gb = torch.autograd.grad(lb, [x, *b.parameters()])
    torch.testing.assert_close(la, lb, atol=1e-10, rtol=1e-10)
    for p, q in zip(ga, gb):
        torch.testing.assert_close(p, q, atol=1e-9, rtol=1e-9)


def test_grid_fits_a_known_function():
    """150 Adam steps on the grid encoding + a linear readout explain > 95% of a smooth 3D function's variance."""
    torch.manual_seed(0)
    enc = GridEncoding(n_levels=3, n_features=2, base_res=4, finest_res=16, init_scale=1e-2)
    head = torch.nn.Linear(enc.out_dim, 1)
    opt = torch.optim.Adam([*enc.parameters(), *head.parameters()], lr=5e-2)
    f = lambda u: torch.sin(6 * u[:, 0]) * torch.cos(4 * u[:, 1]) + u[:, 2] ** 2  # noqa: E731
    for _ in range(150):
        u = torch.rand(512, 3)
        loss = ((head(enc(u))[:, 0] - f(u)) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    u = torch.rand(1024, 3)
    mse = ((head(enc(u))[:, 0] - f(u)) ** 2).mean().item()
    assert mse < 0.05 * f(u).var().item()


def test_nerf_mlp_seed002_configuration():
    f = NerfMLP(aabb=AABB)
    assert len(f.trunk) == 8 and all(layer.out_features == 256 for layer in f.trunk)
    assert f.trunk[0].in_features == 63 and f.trunk[5].in_features == 256 + 63  # skip into the 6th layer's input
    assert f.feature_head.out_features == 256 and f.color[0].in_features == 256 + 27
    assert f.color[0].out_features == 128


def test_nerf_mlp_ipe_reduces_to_pe_and_c2f_window():
    torch.manual_seed(0)
    small = NerfLayers(n_layers=3, width=16, skips=(0,), feature_dim=8, color_width=8)
    pe = NerfMLP(aabb=AABB, layers=small)
    ipe = NerfMLP(aabb=AABB, layers=small, encoding=NerfEncoding(kind="ipe"))
    ipe.load_state_dict(pe.state_dict())
    x, d = _inputs(50, margin=0.0)
    torch.testing.assert_close(ipe(x, d, torch.zeros_like(x)), pe(x, d))
    # A huge footprint blurs every band away: the output no longer depends on the fine position.
    big = torch.full_like(x, 1.0)
    s1, _ = ipe(x, d, big)
    s2, _ = ipe(x + 1e-4, d, big)
    assert (s1 - s2).abs().max() < 1e-3
    with pytest.raises(ValueError, match="encoding='pe'"):
        pe(x, d, torch.zeros_like(x))
    c2f = NerfMLP(aabb=AABB, layers=small, encoding=NerfEncoding(c2f=True))
    assert torch.all(c2f.enc_x.weights() == 0)
    c2f.set_progress(0.5)
    assert float(c2f.enc_x.rho) == pytest.approx(5.0) and float(c2f.enc_d.rho) == pytest.approx(2.0)


def test_trunc_exp_bounded_forward_and_gradient():
    h = torch.tensor([-100.0, 0.0, 10.0, 100.0], requires_grad=True)
    y = trunc_exp(h)
    assert torch.isfinite(y).all() and y[-1] == torch.exp(torch.tensor(15.0))
    (g,) = torch.autograd.grad(y.sum(), h)
    assert torch.isfinite(g).all() and g[-1] > 0 and g[-1] <= torch.exp(torch.tensor(15.0))


def test_finest_grid_resolution_follows_pixel_footprint():
    # 0.12 m box, fx = 600 px at 0.6 m: footprint 1 mm -> 120 cells.
    assert finest_grid_resolution(AABB, fx=600.0, distance=0.6) == 120
    assert finest_grid_resolution(AABB, fx=600.0, distance=1.2) == 60  # twice as far: half the detail
    assert finest_grid_resolution(AABB, fx=600.0, distance=0.6, oversample=2.0) == 240
    assert finest_grid_resolution(AABB, fx=1e6, distance=0.1, max_res=512) == 512
    with pytest.raises(ValueError, match="must be > 0"):
        finest_grid_resolution(AABB, fx=0.0, distance=1.0)


def test_bad_inputs_raise_clear_errors():
    field = _small_grid()
    with pytest.raises(ValueError, match=r"x must be \(N, 3\)"):
        field(torch.zeros(4, 2), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="must match"):
        field(torch.zeros(4, 3), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="aabb"):
        GridField(aabb=[[0, 0, 0], [0, 1, 1]])
    with pytest.raises(ValueError, match="aabb must be"):
        NerfMLP(aabb=torch.zeros(3))


def test_density_levels_keep_fine_levels_out_of_the_geometry():
    """With density_levels=k the density depends on the k coarsest levels only; colour still sees every level."""
    torch.manual_seed(0)
    f = GridField(aabb=AABB, grid=GridSpec(n_levels=4, base_res=4, finest_res=16, backend="torch"), density_levels=2)
    with torch.no_grad():
        f.encoding.table.normal_(std=0.5)
        f.encoding_fine.table.normal_(std=0.5)
    x, d = _inputs(300, torch.float32)
    s0, c0 = f(x, d)
    assert (f.encoding.n_levels, f.encoding_fine.n_levels, f.encoding_fine.first_level) == (2, 2, 2)
    with torch.no_grad():  # levels 2 and 3 live in the colour-only table
        f.encoding_fine.table += torch.randn_like(f.encoding_fine.table)
    s1, c1 = f(x, d)
    torch.testing.assert_close(s0, s1)
    assert (c0 - c1).abs().max() > 1e-3
    g, g_fine = torch.autograd.grad(f(x, d)[0].sum(), [f.encoding.table, f.encoding_fine.table], allow_unused=True)
    assert g.abs().sum() > 0 and g_fine is None
    # The two tables are the levels of one layout: together they give the single-table encoding's features.
    one = GridEncoding(n_levels=4, base_res=4, finest_res=16, backend="torch")
    with torch.no_grad():
        one.table.copy_(torch.cat([f.encoding.table, f.encoding_fine.table]))
    u = torch.rand(50, 3)
    torch.testing.assert_close(one(u), torch.cat([f.encoding(u), f.encoding_fine(u)], -1))
    # A checkpoint from before the split (all levels in encoding.table) loads into the two tables.
    old = {k: v for k, v in f.state_dict().items() if k != "encoding_fine.table"}
    old["encoding.table"] = one.table.detach().clone()
    g2 = GridField(aabb=AABB, grid=GridSpec(n_levels=4, base_res=4, finest_res=16, backend="torch"), density_levels=2)
    g2.load_state_dict(old)
    torch.testing.assert_close(g2(x, d)[1], f(x, d)[1])
    full = GridField(aabb=AABB, grid=GridSpec(n_levels=4, base_res=4, finest_res=16, backend="torch"))
    assert full.density_levels == 4
    with pytest.raises(ValueError, match="density_levels"):
        GridField(aabb=AABB, grid=GridSpec(n_levels=4, base_res=4, finest_res=16), density_levels=5)


def test_base_checkpoint_keeps_density_levels(tmp_path):
    from codesign import pipeline

    torch.manual_seed(0)
    field = pipeline.make_field("fast", AABB, 32, density_levels=3)
    base = pipeline.BaseModel(field.eval(), "fast", None, 16, 0)
    loaded, _ = pipeline.load_base(pipeline.save_base(tmp_path / "base.pt", base, AABB))
    assert loaded.field.density_levels == 3
    x, d = _inputs(50, torch.float32)
    for a, b in zip(field(x, d), loaded.field(x, d)):
        torch.testing.assert_close(a, b)
