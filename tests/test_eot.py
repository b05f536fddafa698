"""Tests for optim/eot.py and the EOT's pose jitter: jitter sizes, held-out refusal, photometric jitter, lights."""

from __future__ import annotations

import math

import pytest
import torch

from codesign.data.types import check_no_heldout
from codesign.geometry.lie import so3_log
from codesign.optim.eot import Photometric, check_finite_image, photometric_jitter
from tests._fields_standin import make_frame


def _frames(n=3):
    return [make_frame(16, 12, seed=i) for i in range(n)]


def test_pose_jitter_statistics_and_pose_untouched():
    """jitter_pose (the one object-pose jitter model) moves the object about its own origin: the relative
    motion inv(obj2cam) @ jittered has rotation-vector and translation stds of the requested sizes."""
    from codesign.optim.problem import jitter_pose

    orig = make_frame(16, 12, seed=0).obj2cam.double()
    keep = orig.clone()
    gen = torch.Generator().manual_seed(0)
    draws = torch.stack([jitter_pose(orig, 2.0, 0.005, gen) for _ in range(400)])
    assert torch.equal(orig, keep)
    rel = torch.linalg.inv(orig) @ draws
    w = so3_log(rel[:, :3, :3])
    assert abs(float(w.std()) - math.radians(2.0)) < 0.15 * math.radians(2.0)
    assert abs(float(rel[:, :3, 3].std()) - 0.005) < 0.15 * 0.005
    again = jitter_pose(orig, 2.0, 0.005, torch.Generator().manual_seed(0))
    torch.testing.assert_close(again, draws[0])
    torch.testing.assert_close(jitter_pose(orig, 0.0, 0.0, gen), orig)


def test_photometric_identity_returns_the_image():
    img = torch.rand(12, 16, 3)
    assert photometric_jitter(img, Photometric()) is img


def test_heldout_frames_refused():
    fr = _frames(3)
    with pytest.raises(ValueError, match="held-out"):
        check_no_heldout(fr, [fr[1]])  # the same object
    with pytest.raises(ValueError, match="standin2"):
        check_no_heldout(fr, [make_frame(16, 12, seed=2)])  # another object, the same name as fr[2]
    check_no_heldout(fr[:2], [fr[2]])
    check_no_heldout(fr, [])


def test_photometric_jitter_differentiable_bounded_and_layouts():
    img = torch.rand(2, 3, 8, 8, requires_grad=True)
    p = Photometric(gains=(1.1, 0.9, 1.0), contrast=1.2, brightness=0.05, noise_std=0.01, noise_seed=3)
    out = photometric_jitter(img, p, channel_dim=1)
    assert out.shape == img.shape and out.min() >= 0 and out.max() <= 1
    out.sum().backward()
    assert torch.isfinite(img.grad).all() and img.grad.abs().sum() > 0
    hwc = photometric_jitter(img.detach().permute(0, 2, 3, 1), p)
    torch.testing.assert_close(hwc, out.detach().permute(0, 2, 3, 1))
    # Contrast/brightness without noise follow the formula clip(c * g * I + b).
    q = Photometric(gains=(1.0, 1.0, 2.0), contrast=0.5, brightness=0.1)
    x = torch.full((1, 1, 3), 0.4)
    torch.testing.assert_close(photometric_jitter(x, q), torch.tensor([[[0.3, 0.3, 0.5]]]))


def test_nan_input_guarded():
    img = torch.rand(4, 4, 3)
    img[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        photometric_jitter(img, Photometric(brightness=0.1))
    with pytest.raises(ValueError, match="NaN"):
        check_finite_image(img)


# ------------------------------------------------------------------------------------------- lighting EOT


# Chromaticities (CIE 1931 2-degree x, y) of the Planckian locus, published values: CIE illuminant A is a
# Planckian radiator at 2856 K with x, y = 0.44757, 0.40745 (CIE 15:2004); the other temperatures are the locus
# to four decimals as tabulated from the CIE 1931 functions (e.g. Wyszecki & Stiles, Color Science, 2nd ed.);
# Kim et al.'s cubic-spline fit of the locus (2002) agrees with every entry within 3e-4.
PLANCKIAN_XY = {
    2000.0: (0.5267, 0.4133),
    2856.0: (0.44757, 0.40745),
    3000.0: (0.4369, 0.4041),
    4000.0: (0.3805, 0.3768),
    5000.0: (0.3451, 0.3516),
    6500.0: (0.3135, 0.3236),
    10000.0: (0.2807, 0.2884),
}
# Linear sRGB -> XYZ (IEC 61966-2-1; D65 white).
SRGB_TO_XYZ = torch.tensor([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]],
                           dtype=torch.float64)


@pytest.mark.parametrize("kelvin", sorted(PLANCKIAN_XY))
def test_blackbody_light_colours_match_the_published_planckian_locus(kelvin):
    """blackbody(K), taken back to XYZ with the standard sRGB matrix, has the published chromaticity of a black
    body at K within 0.003 in x and y.  The tolerance is the colour matching functions' fit (Wyman, Sloan and
    Shirley's Gaussian lobes, ~1 % of the peak): 0.0026 at 2000 K, < 0.001 from 4000 K up.  A 1 % error in
    temperature is 0.001-0.002 at 2000-3000 K; a wrong Planck law or matrix is far outside."""
    from codesign.optim.eot import blackbody

    rgb = torch.tensor(blackbody(kelvin), dtype=torch.float64)
    assert float(rgb.max()) == 1.0 and float(rgb.min()) > 0.0  # in gamut over this range: nothing clipped
    X, Y, Z = (SRGB_TO_XYZ @ rgb).tolist()
    x, y = X / (X + Y + Z), Y / (X + Y + Z)
    want = PLANCKIAN_XY[kelvin]
    assert abs(x - want[0]) < 0.003 and abs(y - want[1]) < 0.003, (kelvin, (x, y), want)


def test_blackbody_range_and_order():
    from codesign.optim.eot import blackbody

    warm, cold = blackbody(2700.0), blackbody(9500.0)
    assert warm[0] == 1.0 > warm[1] > warm[2] and cold[2] == 1.0 > cold[1] > cold[0]
    with pytest.raises(ValueError, match="kelvin"):
        blackbody(1500.0)


def test_light_jitter_draws_deterministic_and_in_range():
    from codesign.optim.eot import LightJitter, Lighting

    lj = LightJitter(p=0.7)
    a = [lj.draw(torch.Generator().manual_seed(3)) for _ in range(1)]
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    a = [lj.draw(g1) for _ in range(200)]
    assert a == [lj.draw(g2) for _ in range(200)]
    lit = [d for d in a if not d.is_identity]
    assert 0.55 < len(lit) / len(a) < 0.85
    for d in lit:
        assert 0.1 * 0.5 <= max(d.ambient) <= 0.8 + 1e-9 and 1 <= len(d.lights) <= 2
        for direction, colour in d.lights:
            assert abs(sum(x * x for x in direction) - 1) < 1e-9 and direction[2] > 0  # the camera's side
            assert 0.1 - 1e-9 <= max(colour) <= 1.1 + 1e-9
    # Off (p = 0) draws only the flat light, and takes as many numbers from the generator.
    g = torch.Generator().manual_seed(0)
    assert all(LightJitter().draw(g) == Lighting() for _ in range(5))
    with pytest.raises(ValueError, match="probabilit"):
        LightJitter(p=1.5)
    with pytest.raises(ValueError, match="kelvin"):
        LightJitter(p=0.5, kelvin=(1000.0, 5000.0))


def test_shade_is_diffuse_lambert_in_linear_light():
    from codesign.colour import linear_to_srgb, srgb_to_linear
    from codesign.optim.eot import Lighting, shade

    rgb = torch.rand(6, 5, 3)
    n = torch.zeros(6, 5, 3)
    n[..., 2] = 1.0  # facing the camera
    assert shade(rgb, n, Lighting()) is rgb
    torch.testing.assert_close(shade(rgb, n, Lighting(ambient=(1.0, 1.0, 1.0), lights=((( 0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),))), rgb,
                               atol=1e-5, rtol=0)
    # A light at 60 degrees from the normal with colour c: lin(rgb) * (ambient + c cos 60).
    L = Lighting(ambient=(0.1, 0.1, 0.1), lights=(((math.sin(math.pi / 3), 0.0, 0.5), (0.8, 0.4, 0.2)),))
    want = linear_to_srgb((srgb_to_linear(rgb) * (0.1 + 0.5 * torch.tensor([0.8, 0.4, 0.2]))).clamp(0, 1))
    torch.testing.assert_close(shade(rgb, n, L), want, atol=1e-5, rtol=0)
    # Facing away from the light: the ambient term only (attached shadow).
    back = Lighting(ambient=(0.2, 0.2, 0.2), lights=(((0.0, 0.0, -1.0), (1.0, 1.0, 1.0)),))
    torch.testing.assert_close(shade(rgb, n, back), linear_to_srgb(srgb_to_linear(rgb) * 0.2), atol=1e-5, rtol=0)


def test_relight_object_changes_only_the_object_and_passes_gradient():
    from codesign.optim.eot import Lighting, relight_object

    image = torch.rand(10, 12, 3)
    rgb = torch.rand(4, 5, 3) * 0.5
    opacity = torch.zeros(4, 5)
    opacity[1:3, 1:4] = 0.5
    rgb = (rgb * opacity[..., None]).requires_grad_(True)
    n = torch.zeros(4, 5, 3)
    n[..., 2] = 1.0
    box = (slice(3, 7), slice(2, 7))
    L = Lighting(ambient=(0.05, 0.05, 0.05), lights=(((0.0, 0.0, 1.0), (1.0, 0.5, 0.2)),))
    out = relight_object(image, rgb, opacity, n, box, L)
    changed = (out - image).abs().sum(-1) > 1e-6
    inside = torch.zeros(10, 12, dtype=torch.bool)
    inside[box] = opacity > 0
    assert changed.any() and not (changed & ~inside).any()
    out.sum().backward()
    assert torch.isfinite(rgb.grad).all() and rgb.grad[1:3, 1:4].abs().sum() > 0
    assert relight_object(image, rgb, opacity, n, box, Lighting()) is image


def test_objective_normals_from_base_density_face_the_camera():
    """The lighting EOT's normals (minus the base density's gradient, camera frame) on the stand-in ball."""
    from codesign.optim.constraints import Budget
    from codesign.optim.eot import LightJitter
    from codesign.optim.problem import CodesignObjective, EOTSettings, ObjectiveFrames, ObjectiveRender
    from codesign.fields.perturbation import PerturbationField
    from tests._fields_standin import AABB, Ball

    frame = make_frame(24, 20, seed=0)
    obj = CodesignObjective(
        perturbation=PerturbationField(AABB), base=Ball(), frames=ObjectiveFrames([frame]),
        estimator=lambda x: x.mean(1),
        task_loss=lambda p, t: (p - t).square().mean(), budget=Budget(),
        render=ObjectiveRender(AABB, {"n_samples": 32}), eot=EOTSettings(lighting=LightJitter(p=1.0)),
    )
    var = obj.variants[0]
    n, box = var.normals, var.cache.box
    op = var.cache.opacity.reshape(box.height, box.width)
    solid = op > 0.9
    cols = (torch.arange(box.width) + box.slices[1].start + 0.5)[None, :] - frame.K.cx
    rows = (torch.arange(box.height) + box.slices[0].start + 0.5)[:, None] - frame.K.cy
    r = (cols**2 + rows**2).sqrt() / 10.0  # the ball's image radius is 60 px/m * 0.2 m / 1.2 m = 10 px
    assert solid.sum() > 100
    torch.testing.assert_close(n.norm(dim=-1)[solid], torch.ones(int(solid.sum())), atol=1e-4, rtol=0)
    # A sphere's normal seen along the ray through image radius r has z = sqrt(1 - r^2), x ~ r cos, y ~ -r sin.
    inner = solid & (r < 0.8)
    assert (n[..., 2][inner] - (1 - r[inner] ** 2).clamp_min(0).sqrt()).abs().max() < 0.15
    assert (n[..., 0][inner & (cols > 3)] > 0.2).all() and (n[..., 0][inner & (cols < -3)] < -0.2).all()
    assert (n[..., 1][inner & (rows > 3)] < -0.2).all()  # image down is camera -y
    loss, logs = obj(0, torch.Generator().manual_seed(0))
    assert torch.isfinite(loss)
