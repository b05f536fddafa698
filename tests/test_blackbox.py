"""Black-box estimators: SPSA/NES gradient estimates through autograd, seeded, against the true gradient."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
import torch
from torch import nn

from codesign.adapters import load_estimator
from codesign.adapters.blackbox import estimate_vjp
from codesign.adapters.card import BlackBoxSpec
from codesign.objectives import miss_loss

SIZE = 6


def _export(tmp: Path) -> None:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.Tanh(), nn.Conv2d(4, 1, 3, padding=1)).eval()
    torch.onnx.export(net, torch.rand(1, 3, SIZE, SIZE), str(tmp / "model.onnx"), opset_version=17, dynamo=False,
                      input_names=["x"], output_names=["y"], dynamic_axes={"x": {0: "b"}, "y": {0: "b"}})


def _card(tmp: Path, gradient: str, queries: int = 2000, downsample: int = 1, seed: int = 0) -> Path:
    p = tmp / f"{gradient}_{queries}_{downsample}_{seed}.toml"
    block = "" if gradient == "autograd" else f"""
        [blackbox]
        queries = {queries}
        sigma = 1e-3
        seed = {seed}
        downsample = {downsample}
    """
    p.write_text(textwrap.dedent(f"""
        [estimator]
        kind = "onnx"
        path = "model.onnx"
        task = "segmentation"
        gradient = "{gradient}"
        [input]
        size = [{SIZE}, {SIZE}]
    """) + textwrap.dedent(block))
    return p


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("bb")
    _export(d)
    return d


def _grad(est, img, target) -> torch.Tensor:
    x = img.clone().requires_grad_(True)
    miss_loss(est(x), target).backward()
    return x.grad


@pytest.mark.parametrize("method", ["spsa", "nes"])
def test_estimate_matches_true_gradient(folder: Path, method: str):
    """Stated threshold: cosine > 0.9 with 2000 queries for a 108-dimensional input (expected ≈ sqrt(K/(K+d)) ≈ 0.95)."""
    img = torch.rand(2, 3, SIZE, SIZE)
    target = (torch.rand(2, SIZE, SIZE) > 0.5).float()
    true = _grad(load_estimator(_card(folder, "autograd")), img, target)
    bb = load_estimator(_card(folder, method))
    est = _grad(bb, img, target)
    assert bb.queries_used == 2 + 2000 * 2  # forward (B=2) + 2000 probes per image
    cos = torch.nn.functional.cosine_similarity(est.flatten(), true.flatten(), dim=0)
    assert cos > 0.9
    # forward values are onnxruntime's, identical to the converted module's up to float rounding
    with torch.no_grad():
        assert torch.allclose(bb(img), load_estimator(_card(folder, "autograd"))(img), atol=1e-5)


def test_seeded_and_low_resolution_directions(folder: Path):
    img = torch.rand(1, 3, SIZE, SIZE)
    target = torch.ones(1, SIZE, SIZE)
    a = _grad(load_estimator(_card(folder, "spsa", 200, 1, seed=3)), img, target)
    b = _grad(load_estimator(_card(folder, "spsa", 200, 1, seed=3)), img, target)
    c = _grad(load_estimator(_card(folder, "spsa", 200, 1, seed=4)), img, target)
    assert torch.equal(a, b) and not torch.equal(a, c)
    # directions drawn at 1/3 resolution (2x2 per channel) give smooth estimates
    d = _grad(load_estimator(_card(folder, "spsa", 200, 3)), img, target)
    assert torch.isfinite(d).all() and d.abs().sum() > 0


def test_estimate_vjp_on_linear_map_is_exact_in_expectation():
    torch.manual_seed(0)
    A = torch.randn(5, 12)
    fn = lambda x: [x.flatten(1) @ A.T]  # noqa: E731
    x = torch.rand(1, 3, 2, 2)
    g = torch.randn(1, 5)
    est = estimate_vjp(fn, x, [g], spec=BlackBoxSpec(queries=20000, sigma=0.1, downsample=1), method="spsa")
    true = (g @ A).view(1, 3, 2, 2)
    assert torch.nn.functional.cosine_similarity(est.flatten(), true.flatten(), dim=0) > 0.99
    with pytest.raises(ValueError, match="queries must be an even number"):
        estimate_vjp(fn, x, [g], spec=BlackBoxSpec(queries=3, sigma=0.1, downsample=1))
