"""Tests for codesign.crosscheck: Mitsuba cameras, colour, lights, gradients, the cross-check metrics.

Tests that render are marked ``needs_mitsuba`` and skip when Mitsuba cannot be imported; tests that differentiate
skip unless the ``llvm_ad_rgb`` variant is usable (LLVM >= 19).  The metrics (transfer ratio, mask IoU, fidelity),
the variant guard and the colours run without Mitsuba.  Renders are tiny (<= 64 px) to keep the file fast.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from codesign.colour import srgb_to_linear
from codesign.crosscheck.compare import CrosscheckRenders, composite, crosscheck, fidelity, mask_iou, transfer_ratio
from codesign.crosscheck.mitsuba import LIGHTS, blackbody_rgb, select_variant
from codesign.data.types import Frame
from codesign.geometry.camera import Intrinsics, project_points

from codesign.crosscheck.mitsuba import has_ad_variant, mitsuba_module, mitsuba_scene, render


def _mitsuba_missing() -> str | None:
    """Why Mitsuba cannot be used here (its ImportError, which names the extra), or None."""
    try:
        mitsuba_module()
    except ImportError as e:
        return str(e)
    return None


needs_mitsuba = pytest.mark.skipif(_mitsuba_missing() is not None, reason=f"Mitsuba 3 not usable: {_mitsuba_missing()}")
needs_ad = pytest.mark.skipif(not has_ad_variant(), reason=f"Mitsuba 3 not usable: {_mitsuba_missing()}" if _mitsuba_missing()
                              else "llvm_ad_rgb unavailable: Dr.Jit needs LLVM >= 19 (apt-get install libllvm19)")

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _quad(half: float = 1.0) -> trimesh.Trimesh:
    """A square in the object's z = 0 plane facing +z, UV (0, 0) at its (-x, -y) corner (trimesh convention)."""
    v = np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]])
    mesh = trimesh.Trimesh(vertices=v, faces=[[0, 1, 2], [0, 2, 3]], process=False)
    mesh.visual = trimesh.visual.TextureVisuals(uv=np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]))
    return mesh


def _facing_pose(distance: float) -> torch.Tensor:
    """Object-to-camera pose putting the object's origin ``distance`` in front of the camera, facing it."""
    T = torch.eye(4, dtype=torch.float64)
    T[2, 3] = -distance
    return T


def _frame_quad_exactly(K: Intrinsics, half: float = 1.0) -> float:
    """Distance at which a quad of half-size ``half`` exactly fills a K.width-wide image."""
    return half * 2.0 * K.fx / K.width


# ------------------------------------------------------------------------------------------------- variant guard


def test_select_variant_needs_llvm_19():
    assert select_variant((19, 1, 7)) == "llvm_ad_rgb"
    assert select_variant((20,)) == "llvm_ad_rgb"
    assert select_variant((15, 0, 6)) == "scalar_rgb"
    assert select_variant(None) == "scalar_rgb"
    assert select_variant(()) == "scalar_rgb"


def _run_python(code: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)


_TINY_RENDER = """
    import numpy as np, torch, trimesh
    from codesign.geometry.camera import Intrinsics
    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0.0]])
    m = trimesh.Trimesh(vertices=v, faces=[[0, 1, 2], [0, 2, 3]], process=False)
    m.visual = trimesh.visual.TextureVisuals(uv=np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]))
    T = torch.eye(4); T[2, 3] = -4.0
    K = Intrinsics(fx=16.0, fy=16.0, cx=8.0, cy=8.0, width=16, height=16)
    rgb, alpha = cm.render(cm.mitsuba_scene(m, np.full((4, 4, 3), 0.5, np.float32), K, T, light="key_warm", spp=4))
    assert torch.isfinite(rgb).all() and alpha.sum() > 10
    print("VARIANT", cm.available_variant())
"""


@needs_mitsuba
def test_render_never_aborts_with_old_llvm():
    """Variant guard, end to end in a fresh process: with LLVM 15 reported (whose LLVM renders abort the process),
    scalar_rgb is picked with a warning, a render completes (rc 0, not an abort), and differentiation is
    refused with a clear error."""
    guard = """
        import sys, warnings
        import codesign.crosscheck, codesign.crosscheck.mitsuba as cm
        assert "mitsuba" not in sys.modules and "drjit" not in sys.modules, "import must stay lazy"
        import drjit
        drjit.detail.llvm_version = lambda: (15, 0, 6)
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            cm.mitsuba_module()
        assert any("scalar_rgb" in str(x.message) for x in w), [str(x.message) for x in w]
    """
    refuse = """
        from codesign.crosscheck.texture_opt import DifferentiableRender
        try:
            DifferentiableRender(m, K, T, texture_shape=(4, 4))
        except RuntimeError as e:
            assert "llvm_ad_rgb" in str(e) and "LLVM" in str(e)
            print("REFUSED")
    """
    r = _run_python("\n".join(textwrap.dedent(c) for c in (guard, _TINY_RENDER, refuse)))
    assert r.returncode == 0, f"scalar fallback failed (rc {r.returncode}): {r.stderr[-2000:]}"
    assert "VARIANT scalar_rgb" in r.stdout and "REFUSED" in r.stdout


def test_missing_mitsuba_names_the_extra(monkeypatch):
    import codesign.crosscheck.mitsuba as cm

    monkeypatch.setitem(sys.modules, "mitsuba", None)  # makes `import mitsuba` raise ImportError
    with pytest.raises(ImportError, match=r"codesign\[mitsuba\]"):
        cm.mitsuba_module.__wrapped__()


# ------------------------------------------------------------------------------------------------------- camera


@needs_mitsuba
def test_projection_matches_project_points():
    """Tiny spheres at known points render where project_points puts them (alpha centroid), within 0.5 px.

    Non-square image, fx != fy, off-centre principal point and a rotated, translated object pose.
    """
    K = Intrinsics(fx=70.0, fy=64.0, cx=27.3, cy=19.1, width=56, height=40)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.from_numpy(Rotation.from_euler("xyz", [20.0, -30.0, 10.0], degrees=True).as_matrix())
    T[:3, 3] = torch.tensor([0.02, -0.01, -0.6], dtype=torch.float64)
    vv, uu = np.mgrid[: K.height, : K.width] + 0.5
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.008)
    sphere.visual = trimesh.visual.TextureVisuals(uv=np.zeros((len(sphere.vertices), 2)))
    for p in ([0.0, 0.0, 0.0], [0.1, 0.05, 0.0], [-0.1, 0.08, 0.05], [0.05, -0.12, -0.03]):
        mesh = sphere.copy()
        mesh.apply_translation(p)
        _, alpha = render(mitsuba_scene(mesh, np.ones((2, 2, 3), np.float32), K, T, light="uniform", spp=128))
        a = alpha.numpy().astype(np.float64)
        assert a.sum() > 1.0, f"sphere at {p} not visible"
        centroid = np.array([(a * uu).sum() / a.sum(), (a * vv).sum() / a.sum()])
        uv, depth = project_points(K, T, torch.tensor([p], dtype=torch.float64))
        assert depth[0] > 0
        err = np.abs(centroid - uv[0].numpy())
        assert err.max() <= 0.5, f"point {p}: Mitsuba {centroid}, project_points {uv[0].tolist()}"


@needs_mitsuba
def test_texture_orientation_follows_trimesh_uv():
    """v = 1 is the texture image's top row (trimesh/OpenGL): the top half of the image shows up on top."""
    K = Intrinsics(fx=16.0, fy=16.0, cx=16.0, cy=16.0, width=32, height=32)
    tex = np.zeros((8, 8, 3), np.float32)
    tex[:4, :, 0] = 1.0  # top rows red
    tex[4:, :, 2] = 1.0  # bottom rows blue
    tex[:, :4, 1] = 0.5  # left columns a bit green
    rgb, alpha = render(mitsuba_scene(_quad(), tex, K, _facing_pose(_frame_quad_exactly(K) * 1.25), light="uniform", spp=4))
    top, bottom = rgb[8:14, 8:24], rgb[18:24, 8:24]
    assert top[..., 0].min() > 0.9 and top[..., 2].max() < 0.1
    assert bottom[..., 2].min() > 0.9 and bottom[..., 0].max() < 0.1
    assert rgb[8:24, 8:14, 1].min() > 0.4 and rgb[8:24, 18:24, 1].max() < 0.1


@needs_mitsuba
def test_scene_rejects_bad_input():
    K = Intrinsics(fx=16.0, fy=16.0, cx=8.0, cy=8.0, width=16, height=16)
    tex = np.full((2, 2, 3), 0.5, np.float32)
    with pytest.raises(ValueError, match="distortion"):
        mitsuba_scene(_quad(), tex, Intrinsics(16.0, 16.0, 8.0, 8.0, 16, 16, (0.1, 0, 0, 0, 0)), _facing_pose(4.0))
    with pytest.raises(ValueError, match="behind the camera"):
        mitsuba_scene(_quad(), tex, K, _facing_pose(-4.0))
    with pytest.raises(ValueError, match="unknown light"):
        mitsuba_scene(_quad(), tex, K, _facing_pose(4.0), light="sunset")
    with pytest.raises(ValueError, match="UV"):
        mitsuba_scene(trimesh.creation.box(), None, K, _facing_pose(4.0))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        mitsuba_scene(_quad(), tex * 3.0, K, _facing_pose(4.0))


# ------------------------------------------------------------------------------------------------------- colour


@needs_mitsuba
def test_uniform_light_reproduces_texture_srgb():
    """Training light: a flat-facing diffuse patch under constant radiance 1 renders its texture's sRGB value.

    Tolerance 1/255 at 4 spp (BSDF-sampled constant environment: weight = albedo, noise-free on a convex patch).
    Colour blocks are 2x2 texels, so bilinear filtering at the block centres only mixes equal texels.
    """
    rng = np.random.default_rng(0)
    colours = rng.uniform(0.05, 0.95, (4, 4, 3)).astype(np.float32)
    tex = colours.repeat(2, 0).repeat(2, 1)
    K = Intrinsics(fx=32.0, fy=32.0, cx=32.0, cy=32.0, width=64, height=64)
    rgb, alpha = render(mitsuba_scene(_quad(), tex, K, _facing_pose(_frame_quad_exactly(K)), light="uniform", spp=4))
    assert float(alpha.min()) == 1.0
    got = rgb.numpy().reshape(4, 16, 4, 16, 3)[:, 5:11, :, 5:11].transpose(0, 2, 1, 3, 4)  # block centres
    err = np.abs(got - colours[:, :, None, None, :])
    assert err.max() <= 1.0 / 255.0, f"max sRGB error {err.max() * 255:.2f}/255"
    # "dim" is the same environment at radiance 0.3: linear values scale by 0.3 exactly.
    dim, _ = render(mitsuba_scene(_quad(), tex, K, _facing_pose(_frame_quad_exactly(K)), light="dim", spp=4))
    lin = srgb_to_linear(torch.from_numpy(np.ascontiguousarray(got)))
    lin_dim = srgb_to_linear(torch.from_numpy(np.ascontiguousarray(dim.numpy().reshape(4, 16, 4, 16, 3)[:, 5:11, :, 5:11].transpose(0, 2, 1, 3, 4))))
    assert torch.allclose(lin_dim, 0.3 * lin, atol=2e-3)


@needs_mitsuba
def test_path_integrator_agrees_with_direct_under_training_light():
    """MIS path tracing converges to the same colours (mean within 0.01 at 64 spp on the patch)."""
    tex = np.full((4, 4, 3), [0.8, 0.4, 0.2], np.float32)
    K = Intrinsics(fx=16.0, fy=16.0, cx=16.0, cy=16.0, width=32, height=32)
    pose = _facing_pose(_frame_quad_exactly(K))
    a, _ = render(mitsuba_scene(_quad(), tex, K, pose, light="uniform", spp=4))
    b, _ = render(mitsuba_scene(_quad(), tex, K, pose, light="uniform", spp=64, integrator="path"))
    assert torch.allclose(a.mean((0, 1)), torch.tensor([0.8, 0.4, 0.2]), atol=2e-3)
    assert torch.allclose(a.mean((0, 1)), b.mean((0, 1)), atol=0.01)


def test_blackbody_colours():
    warm, white, cold = (np.asarray(blackbody_rgb(k)) for k in (3200.0, 6500.0, 9000.0))
    assert warm[0] > warm[1] > warm[2]
    assert np.ptp(white) / white.max() < 0.08  # 6500 K is close to the D65 white point
    assert cold[2] > cold[1] and cold[2] > cold[0]
    with pytest.raises(ValueError):
        blackbody_rgb(0.0)


@needs_mitsuba
def test_every_light_renders_and_keeps_coverage():
    """All lights give finite images with the same alpha; the warm key light is redder than the cool pair."""
    K = Intrinsics(fx=24.0, fy=24.0, cx=12.0, cy=12.0, width=24, height=24)
    box = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    box.visual = trimesh.visual.TextureVisuals(uv=np.zeros((len(box.vertices), 2)))
    pose = _facing_pose(2.0)
    pose[:3, :3] = torch.from_numpy(Rotation.from_euler("xy", [25.0, 35.0], degrees=True).as_matrix())
    white = np.full((2, 2, 3), 0.8, np.float32)
    out = {l: render(mitsuba_scene(box, white, K, pose, light=l, spp=8), seed=1) for l in LIGHTS}
    for l, (rgb, alpha) in out.items():
        assert torch.isfinite(rgb).all() and 0.0 <= float(rgb.min()) and float(rgb.max()) <= 1.0, l
        assert torch.equal(alpha > 0.5, out["uniform"][1] > 0.5), l
    on = out["uniform"][1] > 0.99

    def rb(l: str) -> float:
        rgb = out[l][0][on]
        return float(rgb[:, 0].mean() / rgb[:, 2].mean())

    assert rb("key_warm") > 1.3 > 1.0 > rb("two_lights_cool")
    assert abs(rb("uniform") - 1.0) < 1e-3


# -------------------------------------------------------------------------------------------------- gradients


def _grad_setup(mode: str, spp: int):
    from codesign.crosscheck.texture_opt import DifferentiableRender, composite_srgb

    K = Intrinsics(fx=24.0, fy=24.0, cx=16.0, cy=16.0, width=32, height=32)
    pose = _facing_pose(_frame_quad_exactly(K) * 1.2)
    pose[:3, :3] = torch.from_numpy(Rotation.from_euler("x", [-30.0], degrees=True).as_matrix())
    r = DifferentiableRender(_quad(), K, pose, texture_shape=(8, 8), light="key_warm", spp=spp, mode=mode)
    gen = torch.Generator().manual_seed(1)
    w = torch.rand((32, 32, 3), generator=gen, dtype=torch.float64)
    bg = torch.rand((32, 32, 3), generator=gen)

    def loss(tex_lin: torch.Tensor, seed: int) -> torch.Tensor:
        return (composite_srgb(r(tex_lin, seed=seed), bg).double() * w).sum()

    # Albedos below 0.5 keep the noisy 4-spp pixels under 1, away from the clamp (a kink FD would straddle).
    x0 = (0.1 + 0.4 * torch.rand((8, 8, 3), generator=gen)).requires_grad_(True)
    return loss, x0


def _fd_errors(loss, x0, grad, seed: int, n: int = 12, eps: float = 1e-2) -> np.ndarray:
    rng = np.random.default_rng(0)
    errs = []
    for idx in rng.choice(x0.numel(), size=n, replace=False):
        i, j, c = np.unravel_index(idx, x0.shape)
        xp, xm = x0.detach().clone(), x0.detach().clone()
        xp[i, j, c] += eps
        xm[i, j, c] -= eps
        with torch.no_grad():
            fd = float(loss(xp, seed) - loss(xm, seed)) / (2.0 * eps)
        g = float(grad[i, j, c])
        errs.append(abs(g - fd) / max(abs(fd), 1e-3))
    return np.asarray(errs)


@needs_ad
def test_texture_gradient_matches_finite_differences():
    """Replay mode: dr.wrap'd Mitsuba gradient of a torch loss (sRGB composite, weighted sum) vs central
    differences at the same seed, 4 spp, key_warm light: mean relative error < 0.1%, max < 1%
    (measured: 6e-5 and 2e-4)."""
    loss, x0 = _grad_setup("replay", spp=4)
    L = loss(x0, 7)
    L.backward()
    assert x0.grad is not None and torch.isfinite(x0.grad).all() and x0.grad.abs().sum() > 0
    errs = _fd_errors(loss, x0, x0.grad, seed=7)
    assert errs.mean() < 1e-3 and errs.max() < 1e-2, errs


@needs_ad
def test_unbiased_gradient_is_close_to_finite_differences():
    """Unbiased mode (separate gradient seed) agrees with central differences up to Monte Carlo noise:
    mean relative error < 10%, max < 30% at 16 spp (measured: 6% and 23%)."""
    loss, x0 = _grad_setup("unbiased", spp=16)
    loss(x0, 7).backward()
    errs = _fd_errors(loss, x0, x0.grad, seed=7)
    assert errs.mean() < 0.10 and errs.max() < 0.30, errs


@needs_ad
@pytest.mark.parametrize("mode", ["unbiased", "replay"])
def test_differentiable_render_matches_crosscheck_render(mode):
    """The optimiser's torch-side render + composite equals the cross-check's render + composite (same seed)."""
    from codesign.crosscheck.texture_opt import DifferentiableRender, composite_srgb

    K = Intrinsics(fx=24.0, fy=24.0, cx=12.0, cy=12.0, width=24, height=24)
    pose = _facing_pose(2.5)
    pose[:3, :3] = torch.from_numpy(Rotation.from_euler("y", [30.0], degrees=True).as_matrix())
    tex = np.random.default_rng(2).uniform(0.0, 1.0, (8, 8, 3)).astype(np.float32)
    bg = torch.rand((24, 24, 3), generator=torch.Generator().manual_seed(3))
    rgb, alpha = render(mitsuba_scene(_quad(), tex, K, pose, light="key_warm", spp=4), seed=5)
    want = composite(rgb, alpha, bg)
    r = DifferentiableRender(_quad(), K, pose, texture_shape=(8, 8), light="key_warm", spp=4, mode=mode)
    got = composite_srgb(r(srgb_to_linear(torch.from_numpy(tex)), seed=5), bg)
    assert torch.allclose(got, want, atol=2e-4), float((got - want).abs().max())


# ------------------------------------------------------------------------------------------------ cross-check


def _redness(images: torch.Tensor) -> torch.Tensor:
    """A trivial estimator: probability that a pixel is red, (B, 3, H, W) -> (B, H, W)."""
    r, g, b = images.unbind(1)
    return torch.sigmoid(20.0 * (r - 0.5 * (g + b) - 0.25))


def _frames(n: int = 2, size: int = 32) -> list[Frame]:
    K = Intrinsics(fx=size * 1.2, fy=size * 1.2, cx=size / 2, cy=size / 2, width=size, height=size)
    frames = []
    for i in range(n):
        pose = _facing_pose(3.5 + 0.5 * i)
        pose[:3, :3] = torch.from_numpy(Rotation.from_euler("y", [20.0 * i - 10.0], degrees=True).as_matrix())
        _, alpha = render(mitsuba_scene(_quad(), np.ones((2, 2, 3), np.float32), K, pose, light="uniform", spp=16))
        bg = torch.full((size, size, 3), 0.3)
        bg[..., 1] = 0.5
        frames.append(Frame(background=bg, K=K, obj2cam=pose, mask=(alpha > 0.5).float(), name=f"bg/{i}"))
    return frames


@needs_mitsuba
def test_crosscheck_metrics(tmp_path):
    frames = _frames()
    blue = np.full((4, 4, 3), [0.1, 0.2, 0.8], np.float32)
    red = np.full((4, 4, 3), [0.9, 0.1, 0.1], np.float32)
    m = crosscheck(frames, _quad(), blue, red, _redness, renders=CrosscheckRenders(spp=4, out_dir=tmp_path), nerf_gain=0.8)
    lights = ("uniform", "key_warm", "two_lights_cool")
    for l in lights:
        for v in ("before", "after"):
            assert 0.0 <= m[f"crosscheck.{l}.{v}.iou"] <= 1.0
        assert m[f"crosscheck.{l}.gain"] == pytest.approx(m[f"crosscheck.{l}.after.iou"] - m[f"crosscheck.{l}.before.iou"])
        assert m[f"crosscheck.{l}.transfer_ratio"] == pytest.approx(m[f"crosscheck.{l}.gain"] / 0.8)
    # The red texture is found under the training light, the blue one is not.
    assert m["crosscheck.uniform.after.iou"] > 0.9 and m["crosscheck.uniform.before.iou"] < 0.05
    assert m["crosscheck.transfer_ratio"] == pytest.approx(np.mean([m[f"crosscheck.{l}.transfer_ratio"] for l in lights]))
    assert (tmp_path / "key_warm" / "001_bg_1_after.png").exists()
    assert (tmp_path / "uniform" / "000_bg_0_before_prob.png").exists()


@needs_mitsuba
def test_crosscheck_shows_progress_unless_asked_not_to(capsys):
    frames = _frames(2)
    tex = np.full((2, 2, 3), 0.5, np.float32)
    for progress in (True, False):
        capsys.readouterr()
        crosscheck(frames, _quad(), tex, tex, _redness, renders=CrosscheckRenders(lights=("uniform",), spp=1),
                   progress=progress)
        err = capsys.readouterr().err
        assert ("Mitsuba cross-check" in err and "/4" in err) if progress else err == "", err


@needs_mitsuba
def test_crosscheck_rejects_bad_frames():
    f = _frames(1)[0]
    bad = Frame(background=f.background[:8], K=f.K, obj2cam=f.obj2cam, mask=f.mask)
    tex = np.ones((2, 2, 3), np.float32)
    with pytest.raises(ValueError, match="background"):
        crosscheck([bad], _quad(), tex, tex, _redness, renders=CrosscheckRenders(spp=1))
    with pytest.raises(ValueError, match="lights"):
        crosscheck([f], _quad(), tex, tex, _redness, renders=CrosscheckRenders(lights=("noon",), spp=1))


def test_transfer_ratio_formula():
    r = transfer_ratio({"uniform": 0.3, "key_warm": 0.1}, 0.4)
    assert r["uniform"] == pytest.approx(0.75) and r["key_warm"] == pytest.approx(0.25) and r["mean"] == pytest.approx(0.5)
    r = transfer_ratio({"uniform": 0.3}, {"uniform": 0.6})
    assert r["mean"] == pytest.approx(0.5)
    assert math.isnan(transfer_ratio({"uniform": 0.3}, 0.0)["mean"])


def test_mask_iou_and_composite():
    prob = torch.tensor([[0.9, 0.2], [0.7, 0.6]])
    mask = torch.tensor([[1.0, 1.0], [0.0, 1.0]])
    assert mask_iou(prob, mask) == pytest.approx(2.0 / 4.0)
    assert mask_iou(torch.zeros(2, 2), torch.zeros(2, 2)) == 1.0
    rgb, bg = torch.ones(2, 2, 3), torch.zeros(2, 2, 3)
    out = composite(rgb, torch.tensor([[1.0, 0.5], [0.0, 0.25]]), bg)
    assert torch.allclose(out[..., 0], torch.tensor([[1.0, 0.5], [0.0, 0.25]]))


def test_fidelity_metrics():
    rgb = torch.rand(8, 8, 3)
    alpha = torch.zeros(8, 8)
    alpha[2:6, 2:6] = 1.0
    same = fidelity(rgb, alpha, rgb, alpha)
    assert same["mask_iou"] == 1.0 and same["psnr"] == 100.0 and same["pixels"] == 16  # evaluation.PSNR_MAX
    off = fidelity(rgb, alpha, (rgb + 0.1).clamp(max=10.0), alpha)
    assert off["psnr"] == pytest.approx(20.0, abs=1e-3)  # MSE 0.01


# ------------------------------------------------------------------------------------------ texture optimisation


@needs_ad
def test_optimize_texture_makes_the_object_redder():
    from codesign.crosscheck.texture_opt import TexturePenalty, TextureSchedule, optimize_texture

    frames = _frames(2, size=24)
    blueish = np.full((16, 16, 3), [0.45, 0.35, 0.5], np.float32)

    def loss_fn(prob: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return -(prob * mask).sum() / mask.sum()

    seen = []
    after, hist = optimize_texture(_quad(), blueish, frames, _redness, loss_fn,
                                   TextureSchedule(steps=4, lr=0.1, spp=2, delta_scale=4, callback=seen.append),
                                   penalty=TexturePenalty(budget_lambda=0.1))
    assert len(hist) == 4 and seen == hist
    assert hist[0]["delta_rms"] == 0.0  # zero-initialised change: step 0 renders the original texture
    assert hist[-1]["task"] < hist[0]["task"]
    assert after.shape == (16, 16, 3) and float(after.min()) >= 0.0 and float(after.max()) <= 1.0
    assert float(after[..., 0].mean()) > 0.45 + 0.05


# Last on purpose: once pyrender has loaded Mesa (EGL), importing triton (torch.optim does, lazily) segfaults in
# this environment, so the one pyrender test runs after the optimiser tests (see the report to the lead).
@needs_mitsuba
def test_fidelity_against_pyrender_flat_render():
    """The training light reproduces pyrender's flat render of the default can: mask IoU >= 0.97, object
    PSNR >= 21 dB at 64x64 and 16 spp against the plain render, and >= 26 dB against pyrender's 4x linear-light
    supersample (measured 22.1 and 27.5 dB): the plain render's residual is its texture filtering (GL mip-maps
    built from sRGB texels, isotropic lookups, sRGB MSAA resolve), not the Mitsuba scene (camera, UVs, colour,
    light scale); benchmarks/bench_mitsuba.py reports the 128x128 figures."""
    synth = pytest.importorskip("codesign.data.synth")
    from codesign.data.procedural import make_can
    from codesign.geometry.camera import invert_pose

    can = make_can()
    K = Intrinsics.from_fov(math.radians(40.0), 64, 64)
    c2w = synth.look_at(torch.tensor([0.25, 0.1, 0.12], dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    try:  # the one condition to skip on: no headless GL context here; a failing render is a failure
        synth.offscreen_renderer(8, 8)
    except Exception as e:  # noqa: BLE001 - any GL/EGL failure means "cannot render here"
        pytest.skip(f"pyrender cannot create a headless (EGL) OpenGL context: {type(e).__name__}: {e}")
    ref, mask, _ = synth.render_mesh(can, K, invert_pose(c2w))
    rgb, alpha = render(mitsuba_scene(can, None, K, invert_pose(c2w), light="uniform", spp=16))
    f = fidelity(rgb, alpha, ref, mask)
    assert f["mask_iou"] >= 0.97 and f["psnr"] >= 21.0, f
    ss, ss_mask, _ = synth.render_mesh(can, K, invert_pose(c2w), supersample=4)
    # Supersampled, the mask is the pixel's coverage: fractional on the rim, the same silhouette at 0.5.
    assert float(((ss_mask > 0.5) != (mask > 0.5)).float().mean()) < 0.01
    g = fidelity(rgb * alpha[..., None], alpha, ss, ss_mask)  # both premultiplied by their coverage
    assert g["psnr"] >= 26.0 and g["psnr"] > f["psnr"] + 3.0, (f, g)
