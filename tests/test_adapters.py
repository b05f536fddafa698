"""Estimator contract: cards, preprocessing, torch / TorchScript / python estimators, run-time errors."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
import torch
from torch import nn

from codesign.adapters import load_card, load_estimator
from codesign.adapters.card import parse_card
from codesign.adapters.preprocessing import preprocess
from codesign.adapters.zoo_nets import TinyUNet
from tests._unchecked import unchecked

CARD = """
[estimator]
kind = "torch"
path = "model.pt"
factory = "codesign.adapters.zoo_nets:tinyseg"
task = "segmentation"
[input]
size = [32, 24]
[output]
index = 0
activation = "sigmoid"
channel = 0
"""


def _write(tmp: Path, text: str, name: str = "card.toml") -> Path:
    p = tmp / name
    p.write_text(textwrap.dedent(text))
    return p


@pytest.fixture
def torch_card(tmp_path: Path) -> Path:
    from codesign.adapters.zoo_nets import tinyseg

    torch.manual_seed(0)
    torch.save(tinyseg().state_dict(), tmp_path / "model.pt")
    return _write(tmp_path, CARD)


def test_torch_estimator_contract(torch_card: Path):
    est = load_estimator(torch_card)
    assert not est.training and all(not p.requires_grad for p in est.parameters())
    est.train()  # frozen: stays in eval mode
    assert not est.training
    img = torch.rand(2, 3, 50, 70, requires_grad=True)
    prob = est(img)
    assert prob.shape == (2, 50, 70)
    assert float(prob.min()) >= 0.0 and float(prob.max()) <= 1.0
    prob.mean().backward()
    assert img.grad is not None and torch.isfinite(img.grad).all() and img.grad.abs().sum() > 0


def test_state_dict_matches_module(torch_card: Path):
    from codesign.adapters.zoo_nets import tinyseg

    torch.manual_seed(0)
    ref = tinyseg().eval()
    est = load_estimator(torch_card)
    x = torch.rand(1, 3, 24, 32)
    assert torch.allclose(est(x), torch.sigmoid(ref(x))[:, 0], atol=1e-6)


def test_preprocessing_range_mean_std_bgr_nhwc():
    spec = parse_card(
        {"estimator": {"kind": "python", "entry": "m:f", "task": "segmentation"},
         "input": {"size": [4, 3], "range": [0, 255], "mean": [10.0, 20.0, 30.0], "std": [2.0, 4.0, 5.0],
                   "channels": "BGR", "layout": "NHWC"}},
        "/tmp/x/card.toml",
    ).input
    img = torch.rand(1, 3, 3, 4)
    out = preprocess(img, spec)
    assert out.shape == (1, 3, 4, 3)
    # channel 0 of the network is the image's blue channel, mapped to 0..255 then normalised
    assert torch.allclose(out[0, :, :, 0], (img[0, 2] * 255 - 10) / 2, atol=1e-4)
    assert torch.allclose(out[0, :, :, 2], (img[0, 0] * 255 - 30) / 5, atol=1e-4)


def test_multiple_of_resizes_and_returns_input_resolution(tmp_path: Path):
    (tmp_path / "net.py").write_text(
        "import torch\n"
        "class Net(torch.nn.Module):\n"
        "    def forward(self, x):\n"
        "        assert x.shape[-1] % 16 == 0 and x.shape[-2] % 16 == 0\n"
        "        return {'aux': x[:, :1], 'out': torch.cat([x[:, :1] - 0.5, x[:, 1:2]], 1)}\n"
        "def make(card):\n    return Net()\n"
    )
    card = _write(tmp_path, """
        [estimator]
        kind = "python"
        entry = "net:make"
        task = "segmentation"
        [input]
        multiple_of = 16
        [output]
        name = "out"
        activation = "softmax"
        channel = 1
    """)
    est = load_estimator(card)
    prob = est(torch.rand(1, 3, 37, 51))
    assert prob.shape == (1, 37, 51) and float(prob.min()) > 0 and float(prob.max()) < 1


def test_torchscript_and_classification(tmp_path: Path):
    net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(4, 5)).eval()
    torch.jit.save(torch.jit.trace(net, torch.rand(1, 3, 16, 16)), str(tmp_path / "net.ts"))
    card = _write(tmp_path, """
        [estimator]
        kind = "torchscript"
        path = "net.ts"
        task = "classification"
        [input]
        size = [16, 16]
        [output]
        activation = "softmax"
        channel = 3
    """)
    est = load_estimator(card)
    p = est(torch.rand(3, 3, 20, 20))
    assert p.shape == (3, 5) and torch.allclose(p.sum(1), torch.ones(3), atol=1e-5)
    assert est.target == 3


def test_float64_gradcheck_through_adapter(tmp_path: Path):
    (tmp_path / "net.py").write_text(
        "import torch\n"
        "def make(card):\n"
        "    torch.manual_seed(0)\n"
        "    return torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, padding=1), torch.nn.Tanh(),\n"
        "                               torch.nn.Conv2d(4, 1, 1)).double()\n"
    )
    card = _write(tmp_path, """
        [estimator]
        kind = "python"
        entry = "net:make"
        task = "segmentation"
        [input]
        size = [6, 5]
        mean = [0.4, 0.5, 0.6]
        std = [0.2, 0.3, 0.4]
        channels = "BGR"
    """)
    est = load_estimator(card)
    x = torch.rand(1, 3, 7, 9, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda im: est(im), (x,), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize(
    ("patch", "words"),
    [
        ({"estimator": {"kind": "onnx", "path": "x.onnx", "task": "segmentation", "colour": 1}}, "estimator.colour"),
        ({"estimator": {"kind": "tflite", "task": "segmentation"}}, "estimator.kind"),
        ({"estimator": {"kind": "torch", "factory": "nocolon", "task": "segmentation"}}, "estimator.factory"),
        ({"estimator": {"kind": "python", "entry": "m:f", "task": "tracking"}}, "estimator.task"),
        ({"estimator": {"kind": "python", "entry": "m:f", "task": "segmentation"}, "input": {"size": [128]}}, "input.size"),
        ({"estimator": {"kind": "python", "entry": "m:f", "task": "segmentation"}, "input": {"size": [8, 8], "multiple_of": 8}},
         "exactly one of size"),
        ({"estimator": {"kind": "python", "entry": "m:f", "task": "segmentation"}, "input": {"size": [8, 8], "std": [1, 0, 1]}},
         "input.std"),
        ({"estimator": {"kind": "python", "entry": "m:f", "task": "segmentation"}, "input": {"size": [8, 8]},
          "output": {"activation": "relu"}}, "output.activation"),
        ({"estimator": {"kind": "python", "entry": "m:f", "task": "segmentation"}, "input": {"size": [8, 8]},
          "output": {"index": 0, "name": "a"}}, "index or name"),
        ({"estimator": {"kind": "python", "entry": "m:f", "task": "segmentation"}, "input": {"size": [8, 8]},
          "extra": {}}, "[extra]"),
        ({"estimator": {"kind": "torch", "factory": "m:f", "task": "segmentation", "gradient": "spsa"},
          "input": {"size": [8, 8]}}, "black-box"),
    ],
)
def test_card_errors_name_card_and_key(tmp_path: Path, patch: dict, words: str):
    with pytest.raises(ValueError) as e:
        parse_card(patch, tmp_path / "card.toml")
    msg = str(e.value)
    assert "card.toml" in msg and words in msg and "\n" not in msg


def test_card_missing_files(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="estimator card not found"):
        load_card(tmp_path / "nope.toml")
    card = _write(tmp_path, """
        [estimator]
        kind = "onnx"
        path = "missing.onnx"
        task = "segmentation"
        [input]
        size = [8, 8]
    """)
    with pytest.raises(FileNotFoundError, match=r"card\.toml: estimator\.path = 'missing\.onnx'"):
        load_card(card)
    _write(tmp_path, "[estimator\nkind=", "bad.toml")
    with pytest.raises(ValueError, match="bad.toml: not valid TOML"):
        load_card(tmp_path / "bad.toml")


def test_weights_only_load_refuses_pickled_objects(tmp_path: Path):
    torch.save({"w": TinyUNet(4)}, tmp_path / "model.pt")  # a pickled module, not a state dict
    card = _write(tmp_path, CARD)
    with pytest.raises(ValueError, match="not a weights-only state dict"):
        load_estimator(card)


@pytest.fixture
def python_card(tmp_path: Path):
    """A card over tmp_path/net.py whose behaviour each test writes."""

    def make(body: str, task: str = "segmentation") -> Path:
        (tmp_path / "net.py").write_text("import torch\n" + textwrap.dedent(body))
        return _write(tmp_path, f"""
            [estimator]
            kind = "python"
            entry = "net:make"
            task = "{task}"
            [input]
            size = [8, 8]
        """)

    return make


def test_nan_output_error(python_card):
    # Caught by the probe at load, before any work is done.
    with pytest.raises(ValueError, match=r"card\.toml: output tensor \(1, 1, 8, 8\) has 64 NaN/inf"):
        load_estimator(python_card("def make(card):\n    return lambda x: x[:, :1] * float('nan')\n"))
    # A model that goes NaN only on some inputs: caught when it does.
    est = load_estimator(python_card("def make(card):\n    return lambda x: x[:, :1] / (x.std() > 0).float()\n"))
    with pytest.raises(ValueError, match=r"card\.toml: output tensor \(1, 1, 8, 8\) has 64 NaN/inf"):
        est(torch.full((1, 3, 8, 8), 0.5))


def test_wrong_rank_error(python_card):
    with pytest.raises(ValueError, match=r"card\.toml: segmentation output tensor has shape \(1,\)"):
        load_estimator(python_card("def make(card):\n    return lambda x: x.mean((1, 2, 3))\n"))
    with pytest.raises(ValueError, match="classification output tensor has shape"):
        load_estimator(python_card("def make(card):\n    return lambda x: x\n", task="classification"))


def test_wrong_input_size_errors(python_card):
    with pytest.raises(ValueError, match=r"card\.toml: the network rejected its input tensor of shape \(1, 3, 8, 8\)"):
        load_estimator(python_card(
            "def make(card):\n"
            "    lin = torch.nn.Linear(3 * 10 * 10, 1)\n"
            "    return lambda x: lin(x.flatten(1))\n", task="classification"))
    est = load_estimator(python_card(
        "def make(card):\n"
        "    lin = torch.nn.Linear(3 * 8 * 8, 2)\n"
        "    return lambda x: lin(x.flatten(1))\n", task="classification"))
    with unchecked(), pytest.raises(ValueError, match=r"card\.toml: images tensor has shape \(1, 8, 8, 3\), expected \(B, 3, H, W\)"):
        est(torch.rand(1, 8, 8, 3))
    with pytest.raises(ValueError, match=r"images tensor \(1, 3, 8, 8\) has 1 NaN/inf"):
        est(torch.full((1, 3, 8, 8), 0.5).index_put_((torch.tensor(0),) * 4, torch.tensor(float("inf"))))
    with unchecked(), pytest.raises(ValueError, match="images tensor has dtype torch.uint8"):
        est(torch.zeros(1, 3, 8, 8, dtype=torch.uint8))
