"""The bundled toy zoo (estimators/): committed files load, ONNX and torch agree, the recorded figures hold.

These tests load the committed model files; they never retrain (``python estimators/make_zoo.py`` does).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from codesign.adapters import load_card, load_estimator
from codesign.metrics import iou

ZOO = Path(__file__).resolve().parents[1] / "estimators"
NETS = ["tinyseg", "tinyseg_miss"]


@pytest.mark.parametrize("name", NETS)
def test_zoo_files_load_and_agree(name: str):
    folder = ZOO / name
    for f in ("model.onnx", "model.pt", "card.toml", "card_torch.toml"):
        assert (folder / f).is_file(), f"{folder / f} missing: run python estimators/make_zoo.py"
        assert (folder / f).stat().st_size < 1_000_000
    onnx_est = load_estimator(folder / "card.toml")
    torch_est = load_estimator(folder / "card_torch.toml")
    assert onnx_est.parity < 1e-4
    assert "how" in load_card(folder / "card.toml").notes
    img = torch.rand(2, 3, 128, 128)
    with torch.no_grad():
        a, b = onnx_est(img), torch_est(img)
    assert a.shape == (2, 128, 128)
    assert torch.allclose(a, b, atol=1e-4)


def _heldout(hue: float, label_seed: int, per_background: int, seed: int):
    """Held-out frames exactly as make_zoo.scene_frames makes them (the default scene's settings, 8-bit)."""
    # torch's optimisers import torch._dynamo lazily; importing it after pyrender's EGL context segfaults here
    import torch._dynamo  # noqa: F401

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from codesign.data.frames import make_frames
    from codesign.data.procedural import make_can

    fs = make_frames(make_can(label_hue_deg=hue, seed=label_seed), train_backgrounds=["skimage:coffee"],
                     heldout_backgrounds=["skimage:stereo_motorcycle", "skimage:rocket"], per_background=per_background,
                     resolution=(128, 128), fov_deg=50.0, distance=(0.35, 0.6), max_tilt_deg=30.0, seed=seed)
    images = torch.round(torch.stack([f.image for f in fs.heldout]) * 255) / 255
    masks = torch.stack([f.mask for f in fs.heldout])
    return images.permute(0, 3, 1, 2), masks


@pytest.fixture(scope="module")
def default_heldout():
    return _heldout(210.0, 0, 4, seed=0)  # the default scene's 8 held-out frames


def test_default_target_misses_default_can_as_recorded(default_heldout):
    """The default co-design target starts failing on the default scene's held-out frames (figures reproduced)."""
    metrics = json.loads((ZOO / "tinyseg_miss" / "metrics.json").read_text())
    est = load_estimator(ZOO / "tinyseg_miss" / "card.toml")
    img, m = default_heldout
    with torch.no_grad():
        per_frame = iou(est(img), m).numpy()
    np.testing.assert_allclose(per_frame, metrics["iou_default_scene_heldout_per_frame"], atol=0.01)
    assert per_frame.mean() <= 0.3


def test_default_target_finds_other_hues_as_recorded():
    """...while it segments a can whose label hue is far from the default (the recorded held-out IoU)."""
    metrics = json.loads((ZOO / "tinyseg_miss" / "metrics.json").read_text())
    est = load_estimator(ZOO / "tinyseg_miss" / "card.toml")
    img, m = _heldout(120.0, 1, 5, seed=12)
    with torch.no_grad():
        found = float(iou(est(img), m).mean())
    assert found == pytest.approx(metrics["iou_by_hue_heldout"]["120"], abs=0.01)
    assert found >= 0.7


def test_tinyseg_finds_default_can_as_recorded(default_heldout):
    metrics = json.loads((ZOO / "tinyseg" / "metrics.json").read_text())
    est = load_estimator(ZOO / "tinyseg" / "card.toml")
    img, m = default_heldout
    with torch.no_grad():
        per_frame = iou(est(img), m).numpy()
    np.testing.assert_allclose(per_frame, metrics["iou_default_scene_heldout_per_frame"], atol=0.01)
    assert per_frame.mean() >= 0.7


def test_recorded_figures_match_card_notes():
    for name in NETS:
        metrics = json.loads((ZOO / name / "metrics.json").read_text())
        notes = load_card(ZOO / name / "card.toml").notes
        assert notes["iou_default_scene_heldout_frames"] == pytest.approx(metrics["iou_default_scene_heldout"], abs=1e-4)
        assert np.isfinite(metrics["iou_other_hues_heldout"])
