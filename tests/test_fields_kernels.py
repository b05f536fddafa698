"""The grid field's MLP kernels: compiled and bfloat16 heads match eager float32; the choice is by measurement."""

from __future__ import annotations

import torch

from codesign.config import TrainCfg
from codesign.fields import GridField, GridMLPSpec, GridSpec
from codesign.fields import kernels

AABB = [[-0.05, -0.05, -0.06], [0.05, 0.05, 0.06]]


def _field(**kw) -> GridField:
    torch.manual_seed(0)
    return GridField(aabb=AABB, grid=GridSpec(n_levels=4, base_res=4, finest_res=16, log2_table_size=12),
                     mlp=GridMLPSpec(**kw), density_levels=2)


def _run(field: GridField, n: int = 300) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    gen = torch.Generator().manual_seed(1)
    x = (torch.rand(n, 3, generator=gen) - 0.5) * 0.1
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1)
    field.zero_grad(set_to_none=True)
    sigma, rgb = field(x, d)
    (sigma.sum() * 1e-3 + (rgb * torch.linspace(0, 1, 3)).sum()).backward()
    return sigma.detach(), rgb.detach(), [p.grad.clone() for p in field.parameters()]


def test_compiled_heads_match_eager_values_and_gradients():
    """torch.compile of both MLP heads (density with the finer levels' features passed on, colour with its SH
    encoding) gives eager's sigma, rgb and every parameter's gradient, grid table included."""
    ref, got = _field(), _field(mlp_kernel="compiled")
    ref.train(), got.train()
    s0, c0, g0 = _run(ref)
    s1, c1, g1 = _run(got)
    torch.testing.assert_close(s1, s0, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(c1, c0, rtol=1e-5, atol=1e-6)
    for a, b in zip(g0, g1):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-6)
    # A second batch of another size reuses the graph (the batch dimension is dynamic) and still agrees.
    s0, c0, _ = _run(ref, 257)
    s1, c1, _ = _run(got, 257)
    torch.testing.assert_close(c1, c0, rtol=1e-5, atol=1e-6)


def test_compiled_kernel_is_training_only():
    """Out of training (eval mode, or no-grad passes such as occupancy updates) the field runs eagerly."""
    f = _field(mlp_kernel="compiled").eval()
    x = torch.zeros(4, 3)
    assert not kernels._use_compiled(f.mlp_kernel, x, f.training)
    f.train()
    assert kernels._use_compiled(f.mlp_kernel, x, f.training)
    with torch.no_grad():
        assert not kernels._use_compiled(f.mlp_kernel, x, f.training)
    assert not kernels._use_compiled(f.mlp_kernel, x.double(), f.training)  # float64: eager float64


def test_bfloat16_heads_close_to_float32():
    """bfloat16 GEMMs keep the field's outputs within bf16 rounding of float32, and its gradients' direction."""
    ref, bf = _field(), _field(mlp_precision="bfloat16")
    s0, c0, g0 = _run(ref)
    s1, c1, g1 = _run(bf)
    assert s1.dtype == torch.float32 and c1.dtype == torch.float32
    assert float((c1 - c0).abs().max()) < 2e-2
    for a, b in zip(g0, g1):
        if a.norm() > 0:
            assert float(torch.nn.functional.cosine_similarity(a.flatten(), b.flatten(), dim=0)) > 0.98


def test_choice_is_the_fastest_agreeing_candidate_and_is_cached(tmp_path, monkeypatch):
    cache = tmp_path / "k.json"
    f = _field()
    cands = [("eager", "float32"), ("eager", "bfloat16")]
    ticks = {"eager/float32": 3.0, "eager/bfloat16": 1.0}
    clock = {"t": 0.0, "running": False}

    def perf_counter() -> float:  # a clock under test control: each timed run costs its candidate's ticks
        if clock["running"]:
            clock["t"] += ticks[f"{f.mlp_kernel}/{f.mlp_precision}"]
        clock["running"] = not clock["running"]
        return clock["t"]

    monkeypatch.setattr(kernels.time, "perf_counter", perf_counter)
    choice = kernels.choose_mlp_kernel(f, n=64, repeats=3, cache=cache, candidates=cands)
    assert (choice.kernel, choice.precision) == ("eager", "bfloat16")
    assert (f.mlp_kernel, f.mlp_precision) == ("eager", "bfloat16")
    assert choice.ms["eager/float32"] > 2.5 * choice.ms["eager/bfloat16"] and not choice.cached

    # The same machine and field shape: the cached choice, without measuring again.
    def no_measuring(*a, **k):
        raise AssertionError("measured again")

    monkeypatch.setattr(kernels, "_fwd_bwd", no_measuring)
    g = _field()
    again = kernels.choose_mlp_kernel(g, n=64, cache=cache, candidates=cands)
    assert again.cached and (g.mlp_kernel, g.mlp_precision) == ("eager", "bfloat16")
    # A gain within timing noise does not replace eager float32.
    ticks["eager/bfloat16"] = 2.95
    h = _field()
    assert kernels.choose_mlp_kernel(h, n=64, repeats=3, cache=False, candidates=cands).kernel == "eager"
    assert h.mlp_precision == "float32"


def test_candidates_that_fail_or_disagree_are_not_chosen(monkeypatch):
    """A kernel that cannot run here, or whose values disagree with eager float32, is reported and skipped,
    however fast it would be."""
    f = _field()

    def broken(name):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(kernels, "_compiled_fn", broken)
    choice = kernels.choose_mlp_kernel(f, n=64, repeats=1, cache=False, candidates=[("compiled", "float32")])
    assert (choice.kernel, choice.precision) == ("eager", "float32")
    assert "cannot run here" in choice.rejected["compiled/float32"]

    def wrong(name):  # a "fast" kernel that gets the maths wrong
        return lambda *args: kernels._mlp_math(*args[:3]) * 1.5 if name == "mlp" else kernels._colour_math(*args)

    monkeypatch.setattr(kernels, "_compiled_fn", wrong)
    choice = kernels.choose_mlp_kernel(f, n=64, repeats=1, cache=False, candidates=[("compiled", "float32")])
    assert (choice.kernel, choice.precision) == ("eager", "float32")
    assert "disagrees" in choice.rejected["compiled/float32"]


def test_training_kernel_from_config(monkeypatch):
    from codesign.base_field import choose_training_kernel

    f = _field()
    short = TrainCfg(max_seconds=5.0)
    assert (choose_training_kernel(f, short).kernel, f.mlp_precision) == ("eager", "float32")  # not measured
    fixed = TrainCfg(max_seconds=5.0, mlp_kernel="eager", mlp_precision="bfloat16")
    c = choose_training_kernel(f, fixed)
    assert (c.kernel, c.precision, c.reason) == ("eager", "bfloat16", "set in [train]")
    # A long training on a CPU without bf16 units measures float32 kernels only.
    seen = {}
    monkeypatch.setattr(kernels, "has_bf16_units", lambda: False)
    monkeypatch.setattr(kernels, "choose_mlp_kernel", lambda field, candidates, announce: seen.setdefault("c", candidates))
    choose_training_kernel(f, TrainCfg(max_seconds=180.0))
    assert seen["c"] == [("eager", "float32"), ("compiled", "float32"), ("fused", "float32")]
