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


def _default_can_per_frame_iou(name: str, default_heldout) -> tuple[np.ndarray, dict]:
    """Per-frame IoU of zoo net ``name`` on the default scene's held-out frames, and its recorded metrics."""
    metrics = json.loads((ZOO / name / "metrics.json").read_text())
    est = load_estimator(ZOO / name / "card.toml")
    img, m = default_heldout
    with torch.no_grad():
        return iou(est(img), m).numpy(), metrics


def test_default_target_misses_default_can_as_recorded(default_heldout):
    """The default co-design target starts failing on the default scene's held-out frames (figures reproduced)."""
    per_frame, metrics = _default_can_per_frame_iou("tinyseg_miss", default_heldout)
    np.testing.assert_allclose(per_frame, metrics["iou_default_scene_heldout_per_frame"], atol=0.01)
    assert per_frame.mean() <= 0.3


def test_tinyseg_finds_default_can_as_recorded(default_heldout):
    per_frame, metrics = _default_can_per_frame_iou("tinyseg", default_heldout)
    np.testing.assert_allclose(per_frame, metrics["iou_default_scene_heldout_per_frame"], atol=0.01)
    assert per_frame.mean() >= 0.7


def test_default_target_finds_other_hues_as_recorded():
    """...while it segments a can whose label hue is far from the default (the recorded held-out IoU)."""
    metrics = json.loads((ZOO / "tinyseg_miss" / "metrics.json").read_text())
    est = load_estimator(ZOO / "tinyseg_miss" / "card.toml")
    img, m = _heldout(120.0, 1, 5, seed=12)
    with torch.no_grad():
        found = float(iou(est(img), m).mean())
    assert found == pytest.approx(metrics["iou_by_hue_heldout"]["120"], abs=0.01)
    assert found >= 0.7


def test_toy_detector_files_load_and_agree():
    """tinydet_miss: the ONNX card (its graph ends in a Sigmoid; tap = true) and the torch card (logits) agree."""
    folder = ZOO / "tinydet_miss"
    for f in ("model.onnx", "model.pt", "card.toml", "card_torch.toml"):
        assert (folder / f).is_file() and (folder / f).stat().st_size < 1_000_000
    onnx_est, torch_est = load_estimator(folder / "card.toml"), load_estimator(folder / "card_torch.toml")
    assert onnx_est.parity < 1e-3 and any("tapped the logits" in r for r in onnx_est.repairs)
    img = torch.rand(2, 3, 128, 128)
    with torch.no_grad():
        a, b = onnx_est.predict(img), torch_est.predict(img)
    assert a.boxes.shape == (2, 256, 4) and a.prob.shape == (2, 256)
    assert torch.allclose(a.boxes, b.boxes, atol=1e-3) and torch.allclose(a.logp, b.logp, atol=1e-3)


def test_toy_detector_misses_the_default_can_and_finds_others(default_heldout):
    """The detection target fails on the default scene's held-out frames (success ≤ 0.3) and succeeds on a can
    of another label hue on the same photos, scored by the one success criterion (codesign.metrics.task_scores)."""
    from codesign.metrics import task_scores

    est = load_estimator(ZOO / "tinydet_miss" / "card.toml")
    img, m = default_heldout
    other, m_other = _heldout(120.0, 1, 5, seed=12)
    with torch.no_grad():
        miss = task_scores(est.predict(img), m)["success"]
        found = task_scores(est.predict(other), m_other)["success"]
    assert float(miss.mean()) <= 0.3 and float(found.mean()) >= 0.8
    metrics = json.loads((ZOO / "tinydet_miss" / "metrics.json").read_text())
    assert miss.tolist() == metrics["success_default_scene_heldout_per_frame"]


def test_recorded_figures_match_card_notes():
    for name in NETS:
        metrics = json.loads((ZOO / name / "metrics.json").read_text())
        notes = load_card(ZOO / name / "card.toml").notes
        assert notes["iou_default_scene_heldout_frames"] == pytest.approx(metrics["iou_default_scene_heldout"], abs=1e-4)
        assert np.isfinite(metrics["iou_other_hues_heldout"])


# ------------------------------------------------------ relighting used by make_zoo (codesign.data.synth)


def test_normals_from_depth_of_a_tilted_plane():
    from codesign.data.synth import normals_from_depth
    from codesign.geometry.camera import Intrinsics

    K = Intrinsics(fx=40.0, fy=44.0, cx=16.0, cy=12.0, width=32, height=24)
    n = np.array([0.3, -0.4, 0.8])
    n /= np.linalg.norm(n)
    p0 = np.array([0.0, 0.0, -1.0])
    u = (np.arange(32) + 0.5 - K.cx) / K.fx
    v = (np.arange(24) + 0.5 - K.cy) / K.fy
    r = np.stack(np.broadcast_arrays(u[None, :], -v[:, None], -np.ones((24, 1))), -1)  # rays with z = -1
    depth = (p0 @ n) / (r @ n)  # z-depth along each ray
    mask = np.ones((24, 32), np.float32)
    mask[:, :3] = 0  # an edge: one-sided differences there
    got = normals_from_depth(depth.astype(np.float32), mask, K)
    np.testing.assert_allclose(got[mask > 0], np.broadcast_to(n, (int(mask.sum()), 3)), atol=2e-3)
    assert (got[mask == 0] == 0).all()


def test_relight_flat_light_is_identity_and_lambert_in_linear_light():
    from codesign.colour import linear_to_srgb, srgb_to_linear
    from codesign.data.synth import DirectionalLight, relight

    rng = np.random.default_rng(0)
    rgb = rng.random((5, 6, 3)).astype(np.float32)
    n = np.zeros((5, 6, 3), np.float32)
    n[..., 2] = 1.0
    np.testing.assert_allclose(relight(rgb, n, ambient=(1.0, 1.0, 1.0)), rgb, atol=1e-5)
    lit = relight(rgb, n, ambient=(0.0, 0.0, 0.0), lights=(DirectionalLight((0.0, 0.6, 0.8), (1.0, 0.5, 0.25)),))
    want = linear_to_srgb((srgb_to_linear(torch.from_numpy(rgb)) * 0.8 * torch.tensor([1.0, 0.5, 0.25])).clamp(0, 1))
    np.testing.assert_allclose(lit, want.numpy(), atol=1e-4)


def _lit_heldout(hue: float, label_seed: int, per_background: int, seed: int, spec: dict):
    """make_zoo.scene_frames(..., light=...): the held-out frames with the can relit under ``spec`` (8-bit)."""
    import torch._dynamo  # noqa: F401  (before pyrender's EGL context, see _heldout)

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from codesign.colour import blackbody_rgb
    from codesign.data.frames import make_frames
    from codesign.data.procedural import make_can
    from codesign.data.synth import DirectionalLight, MeshRenderer, normals_from_depth, relight

    def colour(kelvin: float, weight: float) -> tuple:
        c = np.asarray(blackbody_rgb(kelvin))
        return tuple(float(x) for x in c / c.max() * weight)

    lights = tuple(DirectionalLight(tuple(l["direction"]), colour(l["kelvin"], l["weight"])) for l in spec["lights"])
    mesh = make_can(label_hue_deg=hue, seed=label_seed)
    fs = make_frames(mesh, train_backgrounds=["skimage:coffee"], heldout_backgrounds=["skimage:stereo_motorcycle", "skimage:rocket"],
                     per_background=per_background, resolution=(128, 128), fov_deg=50.0, distance=(0.35, 0.6),
                     max_tilt_deg=30.0, seed=seed)
    renderer = MeshRenderer(mesh, "flat")
    images = []
    for f in fs.heldout:
        rgb, mask, depth = renderer.render_numpy(f.K, f.obj2cam)
        lit = relight(rgb, normals_from_depth(depth, mask, f.K), ambient=(float(spec["ambient"]),) * 3, lights=lights)
        img = lit * mask[..., None] + f.background.numpy() * (1.0 - mask[..., None])
        images.append(torch.from_numpy(np.round(img * 255) / 255))
    return torch.stack(images).float().permute(0, 3, 1, 2), torch.stack([f.mask for f in fs.heldout])


@pytest.mark.parametrize("light", ["key_warm", "two_lights_cool"])
def test_default_target_misses_default_can_under_lights_and_finds_others(light: str):
    """Under the cross-check's lights (relit held-out frames, make_zoo.EVAL_LIGHTS) the miss net still misses the
    default can and tells a far-hue can apart from it (the figures make_zoo recorded, reproduced)."""
    metrics = json.loads((ZOO / "tinyseg_miss" / "metrics.json").read_text())
    rec = metrics["lit"][light]
    est = load_estimator(ZOO / "tinyseg_miss" / "card.toml")
    img, m = _lit_heldout(210.0, 0, 4, 0, metrics["eval_lights"][light])
    with torch.no_grad():
        per_frame = iou(est(img), m).numpy()
    np.testing.assert_allclose(per_frame, rec["iou_default_scene_heldout_per_frame"], atol=0.02)
    assert per_frame.mean() <= 0.3
    img, m = _lit_heldout(120.0, 1, 5, 12, metrics["eval_lights"][light])
    with torch.no_grad():
        found = float(iou(est(img), m).mean())
    assert found == pytest.approx(rec["iou_by_hue_heldout"]["120"], abs=0.02)
    assert found >= per_frame.mean() + 0.4
