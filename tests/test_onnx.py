"""ONNX estimators: conversion parity, gradients vs torch, and repair of broken third-party graph forms."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from codesign.adapters import load_estimator
from codesign.adapters.onnx import convert_onnx, onnx_session, repair_model, run_session
from codesign.adapters.zoo_nets import TinyUNet
from codesign.objectives import miss_loss

SIZE = 16


def _card(tmp: Path, model: str = "model.onnx", extra: str = "") -> Path:
    p = tmp / "card.toml"
    p.write_text(textwrap.dedent(f"""
        [estimator]
        kind = "onnx"
        path = "{model}"
        task = "segmentation"
        {extra}
        [input]
        size = [{SIZE}, {SIZE}]
        [output]
        activation = "sigmoid"
    """))
    return p


@pytest.fixture(scope="module")
def tiny_unet_onnx(tmp_path_factory) -> tuple[Path, TinyUNet]:
    torch.manual_seed(0)
    net = TinyUNet(width=4).eval()
    d = tmp_path_factory.mktemp("unet")
    torch.onnx.export(net, torch.rand(1, 3, SIZE, SIZE), str(d / "model.onnx"), opset_version=17, dynamo=False,
                      input_names=["image"], output_names=["logits"], dynamic_axes={"image": {0: "b"}, "logits": {0: "b"}})
    return d, net


def test_parity_and_gradient_match_torch(tiny_unet_onnx):
    d, net = tiny_unet_onnx
    est = load_estimator(_card(d))
    assert est.parity < 1e-5  # measured 1e-7-ish: fp32 rounding only
    img = torch.rand(2, 3, 24, 20)
    target = torch.zeros(2, 24, 20)
    target[:, 6:18, 5:15] = 1

    x1 = img.clone().requires_grad_(True)
    miss_loss(est(x1), target).backward()
    # the same architecture in torch behind the same preprocessing
    x2 = img.clone().requires_grad_(True)
    small = torch.nn.functional.interpolate(x2, size=(SIZE, SIZE), mode="bilinear", align_corners=False, antialias=True)
    logits = torch.nn.functional.interpolate(net(small), size=(24, 20), mode="bilinear", align_corners=False)
    miss_loss(torch.sigmoid(logits[:, 0]), target).backward()
    cos = torch.nn.functional.cosine_similarity(x1.grad.flatten(), x2.grad.flatten(), dim=0)
    assert cos >= 0.999
    assert torch.allclose(x1.grad, x2.grad, atol=1e-5, rtol=1e-3)


def test_parity_refused_above_tolerance_unless_forced(tiny_unet_onnx):
    d, _ = tiny_unet_onnx
    card = _card(d, extra="parity_tol = 1e-12")
    try:
        est = load_estimator(card)
    except ValueError as e:  # conversion not bit-exact: refused with the figure and the fix
        assert "differs from onnxruntime by" in str(e) and "force=True" in str(e)
        est = load_estimator(card, force=True)
    assert est.parity <= 1e-5


# --------------------------------------------------------------- hand-written graphs in broken forms
def _conv_weights(rng, cout, cin, k):
    return (rng.standard_normal((cout, cin, k, k)) * 0.3).astype(np.float32), (rng.standard_normal(cout) * 0.1).astype(np.float32)


def _save(model, path: Path) -> Path:
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _io(h=SIZE, w=SIZE, cout=1, oh=None, ow=None):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["b", 3, h, w])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["b", cout, oh or h, ow or w])
    return x, y


def graph_constant_weights(rng) -> onnx.ModelProto:
    """Conv weights stored in Constant nodes, bias behind an Identity over an initializer."""
    w, b = _conv_weights(rng, 1, 3, 3)
    nodes = [
        helper.make_node("Constant", [], ["W"], value=numpy_helper.from_array(w)),
        helper.make_node("Identity", ["B0"], ["B"]),
        helper.make_node("Conv", ["x", "W", "B"], ["y"], pads=[1, 1, 1, 1]),
    ]
    x, y = _io()
    g = helper.make_graph(nodes, "const", [x], [y], initializer=[numpy_helper.from_array(b, "B0")])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)], ir_version=10)


def graph_same_pads(rng, mode: str) -> onnx.ModelProto:
    """auto_pad SAME_* on an even kernel, a strided conv and a max pool (asymmetric pads)."""
    w1, b1 = _conv_weights(rng, 4, 3, 2)
    w2, b2 = _conv_weights(rng, 1, 4, 3)
    nodes = [
        helper.make_node("Conv", ["x", "W1", "B1"], ["h1"], auto_pad=mode, kernel_shape=[2, 2]),
        helper.make_node("MaxPool", ["h1"], ["h2"], auto_pad=mode, kernel_shape=[2, 2], strides=[2, 2]),
        helper.make_node("Conv", ["h2", "W2", "B2"], ["y"], auto_pad=mode, strides=[2, 2]),
    ]
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 15, 15])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1, 4, 4])
    inits = [numpy_helper.from_array(a, n) for a, n in ((w1, "W1"), (b1, "B1"), (w2, "W2"), (b2, "B2"))]
    g = helper.make_graph(nodes, "same", [x], [y], initializer=inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)], ir_version=10)


def graph_resize(rng, opset: int) -> onnx.ModelProto:
    """Conv at half resolution, then a Resize (opset 18/19/20 forms), ReduceMean with an axes input."""
    w, b = _conv_weights(rng, 2, 3, 3)
    nodes = [
        helper.make_node("Conv", ["x", "W", "B"], ["h"], pads=[1, 1, 1, 1], strides=[2, 2]),
        helper.make_node("Resize", ["h", "", "scales"], ["r"], mode="linear", coordinate_transformation_mode="half_pixel",
                         antialias=0, keep_aspect_ratio_policy="stretch"),
        helper.make_node("ReduceMean", ["r", "axes"], ["y"], keepdims=1),
    ]
    x, y = _io()
    inits = [numpy_helper.from_array(w, "W"), numpy_helper.from_array(b, "B"),
             numpy_helper.from_array(np.array([1, 1, 2, 2], np.float32), "scales"),
             numpy_helper.from_array(np.array([1], np.int64), "axes")]
    g = helper.make_graph(nodes, "resize", [x], [y], initializer=inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)], ir_version=10)


def _ort(model, x):
    return run_session(onnx_session(model.SerializeToString()), x)[0]


@pytest.mark.parametrize(
    ("make", "shape", "form"),
    [
        (lambda r: graph_constant_weights(r), (2, 3, SIZE, SIZE), "Constant"),
        (lambda r: graph_same_pads(r, "SAME_UPPER"), (1, 3, 15, 15), "auto_pad"),
        (lambda r: graph_same_pads(r, "SAME_LOWER"), (1, 3, 15, 15), "auto_pad"),
        (lambda r: graph_resize(r, 18), (2, 3, SIZE, SIZE), "Resize"),
        (lambda r: graph_resize(r, 19), (2, 3, SIZE, SIZE), "Resize"),
        (lambda r: graph_resize(r, 20), (2, 3, SIZE, SIZE), "Resize"),
    ],
    ids=["constant+identity", "same_upper", "same_lower", "resize18", "resize19", "resize20"],
)
def test_repaired_broken_graphs_convert_and_match(make, shape, form):
    model = make(np.random.default_rng(0))
    # the unrepaired graph really is one onnx2torch cannot convert (or convert to a working module)
    with pytest.raises((ValueError, RuntimeError, KeyError)):
        convert_onnx(model, "raw").eval()(torch.zeros(shape))
    repaired, notes = repair_model(model, "test")
    assert any(form in n or (form == "Resize" and "opset" in n) for n in notes)
    net = convert_onnx(repaired, "test").eval()
    x = np.random.default_rng(1).random(shape).astype(np.float32)
    ref = _ort(model, x)  # onnxruntime on the original, broken form
    got = net(torch.from_numpy(x)).detach().numpy()
    assert got.shape == ref.shape
    assert np.max(np.abs(got - ref)) < 1e-4


def test_repairs_do_not_touch_clean_graph(tiny_unet_onnx):
    d, _ = tiny_unet_onnx
    model = onnx.load(str(d / "model.onnx"))
    repaired, notes = repair_model(model)
    # torch's export keeps Resize scales in Constant nodes (and Identity copies of folded BatchNorm weights):
    # only those move; no pads or opset rewrites on a clean opset-17 export
    assert notes and all("Constant" in n or "Identity" in n for n in notes)
    kept = [n.op_type for n in model.graph.node if n.op_type not in ("Constant", "Identity")]
    assert [n.op_type for n in repaired.graph.node] == kept


def test_loading_a_repaired_foreign_file(tmp_path: Path):
    _save(graph_resize(np.random.default_rng(0), 20), tmp_path / "model.onnx")
    est = load_estimator(_card(tmp_path))
    assert any("opset 20 -> 17" in r for r in est.repairs) and est.parity < 1e-4
    x = torch.rand(1, 3, 30, 30, requires_grad=True)
    est(x).sum().backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_unconvertible_op_names_op_and_suggests_blackbox(tmp_path: Path):
    nodes = [helper.make_node("Conv", ["x", "W"], ["c"], pads=[1, 1, 1, 1]),
             helper.make_node("Mish", ["c"], ["h"]),  # opset 18 op without an onnx2torch converter
             helper.make_node("Sigmoid", ["h"], ["y"])]
    x, y = _io()
    w = np.random.default_rng(0).standard_normal((1, 3, 3, 3)).astype(np.float32)
    g = helper.make_graph(nodes, "mish", [x], [y], initializer=[numpy_helper.from_array(w, "W")])
    _save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)], ir_version=10), tmp_path / "model.onnx")
    with pytest.raises(ValueError) as e:
        load_estimator(_card(tmp_path))
    msg = str(e.value)
    assert "Mish" in msg and "spsa" in msg and "python" in msg and "\n" not in msg
    # black-box mode loads the same file
    (tmp_path / "bb.toml").write_text((tmp_path / "card.toml").read_text().replace(
        'task = "segmentation"', 'task = "segmentation"\ngradient = "spsa"'))
    est = load_estimator(tmp_path / "bb.toml")
    assert est(torch.rand(1, 3, SIZE, SIZE)).shape == (1, SIZE, SIZE)


def test_bad_onnx_file(tmp_path: Path):
    (tmp_path / "model.onnx").write_bytes(b"not an onnx file")
    with pytest.raises(ValueError, match=r"card\.toml: estimator\.path = model\.onnx: not a readable ONNX file"):
        load_estimator(_card(tmp_path))
