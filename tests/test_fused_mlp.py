"""The C++ fused MLP kernel (``csrc/mlp.cpp``): the same values and gradients as the eager heads it replaces."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from codesign.fields import kernels
from codesign.extensions import load_mlp_ext, mlp_ext_error

pytestmark = pytest.mark.skipif(load_mlp_ext() is None, reason=f"C++ MLP kernel unavailable: {mlp_ext_error()}")


def _net(widths: tuple[int, ...], seed: int) -> nn.Sequential:
    torch.manual_seed(seed)
    layers: list[nn.Module] = []
    for i in range(len(widths) - 1):
        layers.append(nn.Linear(widths[i], widths[i + 1]))
        if i < len(widths) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _grads(net: nn.Sequential, x: torch.Tensor, gy: torch.Tensor, kernel: str) -> list[torch.Tensor]:
    x = x.clone().requires_grad_(True)
    y = kernels.mlp_head(net, x, kernel=kernel, precision="float32", training=True)
    gs = torch.autograd.grad(y, [x, *net.parameters()], gy)
    return [y.detach(), *gs]


@pytest.mark.parametrize("widths, n", [
    ((16, 64, 16), 70001),     # the density head over many chunks and both threads, a ragged last chunk
    ((47, 64, 64, 3), 1003),   # the colour head: input and output widths that are not multiples of 16
    ((5, 20, 7), 3),           # fewer rows than a register tile, every width padded
    ((33, 96, 80, 17), 130),   # wider than one 64-column tile: the column loop
])
def test_fused_matches_float64_as_closely_as_eager_float32(widths, n):
    """Values and every gradient (input, weights, biases) against a float64 reference: the fused kernel's error
    is of the same order as eager float32's (it sums in another order), never a different answer."""
    net = _net(widths, seed=n)
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(n, widths[0], generator=gen)
    gy = torch.randn(n, widths[-1], generator=gen)
    ref = _grads(net.double(), x.double(), gy.double(), "eager")
    net = net.float()
    eager = _grads(net, x, gy, "eager")
    fused = _grads(net, x, gy, "fused")
    for r, e, f in zip(ref, eager, fused):
        scale = float(r.abs().max())
        err_e = float((e.double() - r).abs().max()) / scale
        err_f = float((f.double() - r).abs().max()) / scale
        assert err_f < max(20 * err_e, 1e-6), (err_f, err_e)


@pytest.mark.parametrize("sh_degree", [1, 2, 3, 4])
def test_fused_colour_head_matches_eager(sh_degree):
    """The colour head's input (the density head's geometry feature as a column view, the fine levels'
    features, the directions' spherical harmonics) is assembled in the kernel and its sigmoid applied there:
    the same rgb and gradients as the eager head (``cat`` + :func:`real_sh` + MLP + sigmoid), directions that
    are not unit length included."""
    gen = torch.Generator().manual_seed(sh_degree)
    n = 777
    h = torch.randn(n, 16, generator=gen)
    fine = torch.randn(n, 6, generator=gen)
    d = torch.randn(n, 3, generator=gen) * 3
    net = _net((15 + 6 + sh_degree**2, 64, 64, 3), seed=2)
    gy = torch.randn(n, 3, generator=gen)
    out = {}
    for kernel in ("eager", "fused"):
        hh, ff = h.clone().requires_grad_(True), fine.clone().requires_grad_(True)
        rgb = kernels.colour_head(net, [hh[:, 1:], ff], d, sh_degree, kernel=kernel, precision="float32",
                                  training=True)
        out[kernel] = [rgb.detach(), *torch.autograd.grad(rgb, [hh, ff, *net.parameters()], gy)]
    for e, f in zip(out["eager"], out["fused"]):
        torch.testing.assert_close(f, e, rtol=1e-4, atol=1e-5)
    assert (out["fused"][1][:, 0] == 0).all()  # the raw-density column is not the colour head's input


def test_fused_no_grad_forward_equals_the_training_forward():
    """Rendering (no gradient) and training run the same forward pass."""
    net = _net((16, 64, 16), 0)
    x = torch.randn(5000, 16)
    with torch.no_grad():
        a = kernels.mlp_head(net, x, kernel="fused", precision="float32", training=False)
    b = kernels.mlp_head(net, x, kernel="fused", precision="float32", training=True)
    assert b.requires_grad and torch.equal(a, b.detach())


def test_fused_relu_mask_is_the_hidden_output_sign():
    """Units that are dead for every sample (bias very negative) pass no gradient to their inputs."""
    net = _net((8, 32, 4), 0)
    with torch.no_grad():
        net[0].bias[:16] = -1e3
    x = torch.randn(300, 8, requires_grad=True)
    y = kernels.mlp_head(net, x, kernel="fused", precision="float32", training=True)
    y.sum().backward()
    assert torch.count_nonzero(net[0].weight.grad[:16]) == 0 and torch.count_nonzero(net[0].weight.grad[16:]) > 0
    assert torch.count_nonzero(net[2].weight.grad[:, :16]) == 0


def test_grid_field_trains_the_same_with_the_fused_kernel():
    """The field's two heads, forward and backward, as :func:`choose_mlp_kernel` checks them: fused agrees with
    eager float32 at the float32 tolerance."""
    from codesign.fields.grid import GridField, GridSpec

    field = GridField(aabb=[[-1, -1, -1], [1, 1, 1]], grid=GridSpec(n_levels=4, base_res=4, finest_res=16),
                      density_levels=2)
    enc, d = kernels._inputs(field, 4099, seed=0)
    field.mlp_kernel = "eager"
    ref = kernels._fwd_bwd(field, enc, d)
    field.mlp_kernel = "fused"
    got = kernels._fwd_bwd(field, enc, d)
    assert kernels._agrees(ref, got, "float32") is None


def test_fused_is_a_float32_cpu_candidate_only(monkeypatch):
    from codesign.fields.grid import GridField, GridMLPSpec, GridSpec

    field = GridField(aabb=[[-1, -1, -1], [1, 1, 1]], grid=GridSpec(n_levels=2, base_res=4, finest_res=8))
    cands = kernels.kernel_candidates(field)
    assert ("fused", "float32") in cands and ("fused", "bfloat16") not in cands
    monkeypatch.setattr(kernels, "fused_available", lambda: False)
    assert all(k != "fused" for k, _ in kernels.kernel_candidates(field))
    with pytest.raises(ValueError, match="float32 only"):
        GridField(aabb=[[-1, -1, -1], [1, 1, 1]], grid=GridSpec(n_levels=2, base_res=4, finest_res=8),
                  mlp=GridMLPSpec(mlp_kernel="fused", mlp_precision="bfloat16"))


def test_fused_falls_back_to_eager_where_it_cannot_run(monkeypatch):
    """float64 inputs (gradient checks) and machines without the build run the eager heads."""
    net = _net((6, 16, 2), 0).double()
    x = torch.randn(10, 6, dtype=torch.float64)
    got = kernels.mlp_head(net, x, kernel="fused", precision="float32", training=True)
    assert got.dtype == torch.float64 and torch.allclose(got, net(x))
    monkeypatch.setattr(kernels, "fused_available", lambda: False)
    net = net.float()
    assert torch.equal(kernels.mlp_head(net, x.float(), kernel="fused", precision="float32", training=True),
                       net(x.float()))


def test_fused_kernel_build_is_keyed_by_the_cpu(monkeypatch):
    """It is built with -march=native: another CPU (a shared home directory) gets a build of its own."""
    from codesign import extensions as _ext

    a = _ext._MLP.name
    monkeypatch.setattr(_ext, "_cpu_signature", lambda: b"model name: another CPU\nflags: sse2")
    assert _ext._MLP.name != a and _ext._MLP.name.startswith("codesign_fields_mlp_")
    assert _ext._GRID.name == _ext.EXT_NAME  # the grid kernel is portable: one build whatever the CPU


def test_config_refuses_a_bfloat16_fused_kernel(tmp_path):
    from codesign.config import TrainCfg

    with pytest.raises(ValueError, match="float32 only"):
        TrainCfg(mlp_kernel="fused", mlp_precision="bfloat16")
    assert TrainCfg(mlp_kernel="fused").mlp_kernel == "fused"


def test_a_cached_choice_is_measured_again_when_the_candidates_change(tmp_path):
    """A choice cached before the fused kernel existed (other candidates) must not hide it from later runs."""
    from codesign.fields.grid import GridField, GridSpec

    field = GridField(aabb=[[-1, -1, -1], [1, 1, 1]], grid=GridSpec(n_levels=2, base_res=4, finest_res=8))
    cache = tmp_path / "kernels.json"
    first = kernels.choose_mlp_kernel(field, n=256, repeats=1, cache=cache, candidates=[("eager", "float32")])
    again = kernels.choose_mlp_kernel(field, n=256, repeats=1, cache=cache, candidates=[("eager", "float32")])
    assert not first.cached and again.cached
    wider = kernels.choose_mlp_kernel(field, n=256, repeats=1, cache=cache,
                                      candidates=[("eager", "float32"), ("fused", "float32")])
    assert not wider.cached and "fused/float32" in wider.ms


def test_fused_passes_non_finite_inputs_through_as_eager_does():
    """A NaN or inf feature must not be hidden by the kernel's ReLU (a silently zeroed NaN would let a broken
    training look healthy): the rows that hold one come out as eager gives them, the others are untouched."""
    net = _net((8, 32, 32, 4), 0)
    x = torch.randn(50, 8)
    x[3, 2] = float("nan")
    x[7, 0] = float("inf")
    with torch.no_grad():
        eager = kernels.mlp_head(net, x, kernel="eager", precision="float32", training=False)
        fused = kernels.mlp_head(net, x, kernel="fused", precision="float32", training=False)
    assert torch.equal(torch.isnan(fused), torch.isnan(eager)) and torch.isnan(fused[3]).all()
    ok = torch.isfinite(eager).all(dim=1)
    torch.testing.assert_close(fused[ok], eager[ok], rtol=1e-4, atol=1e-5)


def test_fused_gradients_are_the_same_run_after_run(monkeypatch):
    """Training at a fixed seed and thread count is reproducible: the threads' weight-gradient sums are added in
    a fixed order, not in the order the threads finish."""
    net = _net((16, 64, 16), 3)
    gen = torch.Generator().manual_seed(0)
    x, gy = torch.randn(40_000, 16, generator=gen), torch.randn(40_000, 16, generator=gen)
    old = torch.get_num_threads()
    torch.set_num_threads(4)  # more tasks than two: two double sums add up alike in either order
    try:
        runs = [_grads(net, x, gy, "fused") for _ in range(4)]
    finally:
        torch.set_num_threads(old)
    for other in runs[1:]:
        assert all(torch.equal(a, b) for a, b in zip(runs[0], other))


def test_training_says_when_it_builds_the_fused_kernel(monkeypatch):
    """A machine that has not run ``make`` builds the kernel before the budget, with a line saying so."""
    from codesign import base_field
    from codesign.config import TrainCfg
    from codesign import extensions as _ext
    from codesign.fields.grid import GridField, GridSpec

    seen = []
    monkeypatch.setattr(_ext, "load_mlp_ext", lambda announce=None: seen.append(announce is not None))
    field = GridField(aabb=[[-1, -1, -1], [1, 1, 1]], grid=GridSpec(n_levels=2, base_res=4, finest_res=8))
    base_field.choose_training_kernel(field, TrainCfg(max_seconds=5.0, mlp_kernel="fused", mlp_precision="float32"),
                                      announce=print)
    assert seen == [True]
    seen.clear()
    base_field.choose_training_kernel(field, TrainCfg(max_seconds=5.0), announce=print)  # short: eager, no build
    assert seen == []
