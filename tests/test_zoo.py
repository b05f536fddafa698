"""The bundled toy zoo (estimators/): committed files load, ONNX and torch agree, and the shipped models do what
their cards say on the default scene.

The behaviour is measured afresh, not read from what make_zoo.py recorded: the default scene's held-out frames
are built through the CLI's own path (``scenes/default.toml`` -> :func:`codesign.pipeline.load_scene` ->
:func:`~codesign.pipeline.build_frames`), the shipped ONNX models score them through their cards with the one
success criterion (:func:`~codesign.pipeline.score_frames`, i.e. :func:`codesign.metrics.task_scores`), and a
can of another label hue is the same scene with ``object.mesh = "procedural:can?hue=120&seed=1"``.  These tests
never retrain (``python estimators/make_zoo.py`` does).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from codesign.adapters import load_card, load_estimator

REPO = Path(__file__).resolve().parents[1]
ZOO = REPO / "estimators"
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


def _scene_heldout(hue: float | None = None, label_seed: int = 1):
    """The default scene's mesh and held-out frames (the CLI's config path); ``hue``: another label hue."""
    # torch's optimisers import torch._dynamo lazily; importing it after pyrender's EGL context segfaults here
    import torch._dynamo  # noqa: F401

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from codesign.pipeline import build_frames, load_scene

    mesh = {} if hue is None else {"object": {"mesh": f"procedural:can?hue={hue:g}&seed={label_seed}"}}
    scene = load_scene(REPO / "scenes" / "default.toml", mesh, need_estimator=False)
    frames = build_frames(scene).heldout
    return scene.mesh, frames


def _images(frames) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, H, W, 3) photos with the object and (N, H, W) masks of ``frames``."""
    return torch.stack([f.image for f in frames]), torch.stack([f.mask for f in frames])


def _scores(name: str, scene_frames, card: str = "card.toml") -> dict:
    from codesign.pipeline import score_frames

    est = load_estimator(ZOO / name / card)
    images, masks = _images(scene_frames[1])
    return score_frames(est, images, masks)


@pytest.fixture(scope="module")
def default_heldout():
    return _scene_heldout()  # the default scene's 8 held-out frames


@pytest.fixture(scope="module")
def other_hue_heldout():
    return _scene_heldout(120.0)  # the same poses and photos, a can whose label hue is 90 deg from the default


def test_default_target_misses_default_can(default_heldout):
    """The default co-design target (tinyseg_miss) fails on the default scene's held-out frames: at most one of
    the 8 frames succeeds (IoU >= 0.5) and the mean IoU stays under 0.3 (make_zoo measured 0.0)."""
    sc = _scores("tinyseg_miss", default_heldout)
    assert len(sc["iou"]) == 8
    assert sc["success"].sum() <= 1 and sc["iou"].mean() <= 0.3, sc["iou"]


def test_tinyseg_finds_default_can(default_heldout):
    sc = _scores("tinyseg", default_heldout)
    assert sc["success"].mean() >= 0.75 and sc["iou"].mean() >= 0.7, sc["iou"]


def test_default_target_finds_other_hues(default_heldout, other_hue_heldout):
    """...while it segments a can whose label hue is far from the default, on the same photos and poses."""
    miss = _scores("tinyseg_miss", default_heldout)
    found = _scores("tinyseg_miss", other_hue_heldout)
    assert found["success"].mean() >= 0.75 and found["iou"].mean() >= 0.7, found["iou"]
    assert found["iou"].mean() >= miss["iou"].mean() + 0.4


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


def test_toy_detector_misses_the_default_can_and_finds_others(default_heldout, other_hue_heldout):
    """The detection target fails on the default scene's held-out frames (success <= 0.3) and succeeds on a can
    of another label hue on the same photos, scored by the one success criterion (codesign.metrics.task_scores)."""
    miss = _scores("tinydet_miss", default_heldout)["success"]
    found = _scores("tinydet_miss", other_hue_heldout)["success"]
    assert float(miss.mean()) <= 0.3 and float(found.mean()) >= 0.8, (miss, found)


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


def _lit_scores(scene_frames, spec: dict) -> dict:
    """tinyseg_miss's scores on the frames with the can's pixels relit under a cross-check light ``spec``
    (make_zoo's EVAL_LIGHTS entry: ambient level, directional lights with a colour temperature and weight):
    :func:`codesign.data.synth.relight` of the flat mesh render, normals from its depth, over the frame's photo."""
    from codesign.data.synth import DirectionalLight, MeshRenderer, normals_from_depth, relight
    from codesign.optim.eot import blackbody
    from codesign.pipeline import score_frames

    mesh, frames = scene_frames
    lights = tuple(DirectionalLight(tuple(l["direction"]), tuple(l["weight"] * c for c in blackbody(l["kelvin"])))
                   for l in spec["lights"])
    renderer = MeshRenderer(mesh, "flat")
    images = []
    for f in frames:
        rgb, mask, depth = renderer.render_numpy(f.K, f.obj2cam)
        lit = relight(rgb, normals_from_depth(depth, mask, f.K), ambient=(float(spec["ambient"]),) * 3, lights=lights)
        images.append(torch.from_numpy(lit * mask[..., None] + f.background.numpy() * (1.0 - mask[..., None])))
    est = load_estimator(ZOO / "tinyseg_miss" / "card.toml")
    return score_frames(est, torch.stack(images).float(), torch.stack([f.mask for f in frames]))


@pytest.mark.parametrize("light", ["key_warm", "two_lights_cool"])
def test_default_target_misses_default_can_under_lights_and_finds_others(light: str, default_heldout, other_hue_heldout):
    """Under the cross-check's lights (the held-out frames relit) the miss net still misses the default can and
    tells a far-hue can apart from it (the lights are make_zoo's EVAL_LIGHTS, as recorded in its metrics.json)."""
    spec = json.loads((ZOO / "tinyseg_miss" / "metrics.json").read_text())["eval_lights"][light]
    miss = _lit_scores(default_heldout, spec)
    found = _lit_scores(other_hue_heldout, spec)
    assert miss["iou"].mean() <= 0.3, miss["iou"]
    assert found["iou"].mean() >= miss["iou"].mean() + 0.4, (miss["iou"], found["iou"])
