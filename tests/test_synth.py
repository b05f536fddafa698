"""pyrender views agree with our camera model: pixel centres, z-depth, flat colour = texture, datasets round-trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image
from torch import Tensor

from codesign.data.procedural import make_can
from codesign.geometry.camera import Intrinsics, invert_pose, pixel_grid, pixel_rays, project_points


@pytest.fixture(scope="module")
def synth():
    """The synth module, or a skip when no headless GL context can be made here."""
    from codesign.data import synth as module

    try:
        module.offscreen_renderer(8, 8)
    except Exception as e:  # noqa: BLE001 - any GL/EGL failure means "cannot render here"
        pytest.skip(f"pyrender cannot create a headless (EGL) OpenGL context: {type(e).__name__}: {e}")
    return module


def _quad(corners: np.ndarray, colour=(128, 128, 128)) -> trimesh.Trimesh:
    img = Image.fromarray(np.full((4, 4, 3), colour, np.uint8))
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    vis = trimesh.visual.TextureVisuals(uv=uv, image=img)
    return trimesh.Trimesh(corners, [[0, 1, 2], [0, 2, 3]], visual=vis, process=False)


def _erode(mask: torch.Tensor) -> torch.Tensor:
    """Mask pixels whose 8 neighbours are all in the mask (away from the silhouette)."""
    return -torch.nn.functional.max_pool2d(-mask[None, None], 3, stride=1, padding=1)[0, 0]


def _first_hits(mesh: trimesh.Trimesh, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest ray/triangle hit per ray (Moller-Trumbore, brute force): (distance (n,), triangle (n,)), inf/-1 on a miss."""
    tri = np.asarray(mesh.triangles)
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d[:, None], e2[None])  # (n, m, 3)
    det = np.einsum("nmc,mc->nm", p, e1)
    ok = np.abs(det) > 1e-15
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o[:, None] - a[None]
    u = np.einsum("nmc,nmc->nm", s, p) * inv
    q = np.cross(s, e1[None])
    v = np.einsum("nc,nmc->nm", d, q) * inv
    t = np.einsum("nmc,mc->nm", q, e2) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    t = np.where(hit, t, np.inf)
    idx = np.argmin(t, axis=1)
    best = t[np.arange(len(o)), idx]
    return best, np.where(np.isfinite(best), idx, -1)


# Off-centre principal point, unequal focal lengths, non-square image: a convention slip shows up.
K_ODD = Intrinsics(fx=90.3, fy=95.1, cx=30.7, cy=36.2, width=64, height=72)


# A quad seen obliquely through K_ODD.
QUAD = np.array([[-0.03, -0.02, 0.0], [0.025, -0.02, 0.0], [0.03, 0.03, 0.0], [-0.02, 0.025, 0.0]])


def _quad_view(synth) -> tuple[Tensor, np.ndarray]:
    """The quad's camera (w2c) and its corners projected to pixels (4, 2)."""
    w2c = invert_pose(synth.look_at(torch.tensor([0.05, -0.06, 0.2]), torch.tensor([0.003, 0.001, 0.0])))
    uv, _ = project_points(K_ODD, w2c, torch.tensor(QUAD, dtype=torch.float64))
    return w2c, uv.numpy()


def _inside_polygon(uv: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whether each point (..., 2) lies inside the convex polygon ``uv`` (n, 2), and its distance to the
    nearest edge line."""
    n = len(uv)
    signed_area = 0.5 * sum(uv[i, 0] * uv[(i + 1) % n, 1] - uv[(i + 1) % n, 0] * uv[i, 1] for i in range(n))
    inside = np.ones(pts.shape[:-1], bool)
    edge_dist = np.full(pts.shape[:-1], np.inf)
    for i in range(n):
        a, b = uv[i], uv[(i + 1) % n]
        normal = np.array([b[1] - a[1], a[0] - b[0]]) / np.linalg.norm(b - a) * np.sign(signed_area)
        s = (pts - a) @ normal
        inside &= s <= 0
        edge_dist = np.minimum(edge_dist, np.abs(s))
    return inside, edge_dist


def test_mask_is_exactly_the_pixel_centres_inside_the_projected_polygon(synth):
    w2c, uv = _quad_view(synth)
    _, mask, _ = synth.render_mesh(_quad(QUAD), K_ODD, w2c)
    inside, edge_dist = _inside_polygon(uv, pixel_grid(K_ODD, dtype=torch.float64).numpy())
    clear = edge_dist > 0.05  # pixel centres within 0.05 px of an edge may fall either way
    assert inside.sum() > 200
    np.testing.assert_array_equal((mask.numpy() > 0)[clear], inside[clear])


def test_supersampled_mask_is_the_pixel_coverage_and_the_image_composites_with_it(synth):
    """supersample=4: the mask is the fraction of each pixel's 4 x 4 sample centres inside the projected quad
    (exact except where a sample centre lies within 0.05/4 px of an edge), and the view is
    colour * coverage + background * (1 - coverage)."""
    w2c, uv = _quad_view(synth)
    S = 4
    rgb, cov, depth = synth.render_mesh(_quad(QUAD, colour=(200, 100, 50)), K_ODD, w2c, supersample=S)
    # Sample k of pixel i sits at i + (k + 0.5) / S = (i S + k + 0.5) / S: a grid S times finer.
    su, sv = np.meshgrid((np.arange(K_ODD.width * S) + 0.5) / S, (np.arange(K_ODD.height * S) + 0.5) / S)
    inside, edge_dist = _inside_polygon(uv, np.stack([su, sv], -1))  # (H S, W S)
    h, w = K_ODD.height, K_ODD.width
    expect = inside.reshape(h, S, w, S).mean(axis=(1, 3))
    clear = (edge_dist > 0.05 / S).reshape(h, S, w, S).all(axis=(1, 3))
    cov = cov.numpy()
    frac = (cov > 0) & (cov < 1)
    assert frac.sum() > 40  # the quad's rim is fractional, not binary
    np.testing.assert_allclose(cov[clear], expect[clear], atol=1e-6)
    # Premultiplied: inside the rim the colour scales with the coverage (flat texture: one colour).
    full = cov == 1
    colour = rgb.numpy()[full].mean(0)
    np.testing.assert_allclose(rgb.numpy()[frac], cov[frac][:, None] * colour[None], atol=2.5 / 255)
    assert (depth.numpy()[cov == 0] == 0).all()


def test_depth_is_z_depth_of_the_pixel_ray_hit(synth):
    can = make_can(segments=32, texture_size=64)
    K = Intrinsics(fx=150.0, fy=152.0, cx=40.3, cy=37.9, width=80, height=76)
    c2w = synth.look_at(torch.tensor([0.2, -0.12, 0.1]), torch.tensor([0.004, -0.002, 0.01]))
    rgb, mask, depth = synth.render_mesh(can, K, invert_pose(c2w))
    # Compare only away from the silhouette, where a pixel's ray and its rasterised fragment see one surface.
    inner = _erode(mask) > 0
    assert inner.sum() > 300
    o, d = pixel_rays(K, c2w.to(torch.float64))
    o, d = o[inner].numpy(), d[inner].numpy()
    t, tri = _first_hits(can, o, d)
    assert np.all(tri >= 0)
    forward = -c2w[:3, 2].numpy()
    z = t * (d @ forward)
    err = np.abs(depth[inner].numpy() - z)
    assert err.max() < 1e-4 * 0.102, f"max depth error {err.max():.2e} m"
    assert torch.all(depth[mask == 0] == 0) and torch.all(rgb[mask == 0] == 0)


def test_flat_lighting_returns_the_texture_colour(synth):
    corners = np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.05, 0.05, 0.0], [-0.05, 0.05, 0.0]])
    colour = (31, 140, 222)
    w2c = invert_pose(synth.look_at(torch.tensor([0.02, 0.03, 0.25]), torch.zeros(3)))
    rgb, mask, _ = synth.render_mesh(_quad(corners, colour), K_ODD, w2c)
    want = torch.tensor(colour, dtype=torch.float32) / 255.0
    inner = _erode(mask) > 0
    assert inner.sum() > 1000
    # Inside: the texel value itself, to 8-bit read-back.  Silhouette pixels too, up to the rounding that
    # un-premultiplying a partly covered (alpha 1/4) 8-bit pixel amplifies.
    torch.testing.assert_close(rgb[inner], want.expand(int(inner.sum()), 3), atol=0.51 / 255, rtol=0)
    edge = (mask > 0) & ~inner
    torch.testing.assert_close(rgb[edge], want.expand(int(edge.sum()), 3), atol=2.51 / 255, rtol=0)


def test_flat_colour_follows_the_uv_map(synth):
    """With a texture whose red = u and green = v, each pixel shows the UV its ray hits (by barycentrics)."""
    can = make_can(segments=48)
    n = 256
    ramp = (np.arange(n) + 0.5) / n
    grad = np.stack(np.broadcast_arrays(ramp[None, :], ramp[::-1, None], np.full((1, 1), 0.5)), axis=-1)
    can.visual = trimesh.visual.TextureVisuals(uv=can.visual.uv, image=Image.fromarray(np.round(grad * 255).astype(np.uint8)))
    K = Intrinsics.from_fov(math.radians(30.0), 96, 96)
    c2w = synth.look_at(torch.tensor([0.17, 0.1, 0.09]), torch.zeros(3))
    rgb, mask, _ = synth.render_mesh(can, K, invert_pose(c2w))
    o, d = pixel_rays(K, c2w.to(torch.float64))
    sel = mask > 0
    o, d = o[sel].numpy(), d[sel].numpy()
    t, tri = _first_hits(can, o, d)
    assert np.all(tri >= 0)
    hits = o + t[:, None] * d
    bary = trimesh.triangles.points_to_barycentric(can.triangles[tri], hits)
    uv = np.einsum("nk,nkc->nc", bary, can.visual.uv[can.faces[tri]])
    # Part hit (side 0, top 1, bottom 2): pixels next to a part boundary mix two UV charts in MSAA; skip them.
    part = torch.full(mask.shape, -1.0)
    part[sel] = torch.tensor(np.where(uv[:, 1] >= 1 / 3, 0.0, np.where(uv[:, 0] < 1 / 3, 1.0, 2.0)), dtype=torch.float32)
    hi = torch.nn.functional.max_pool2d(part[None, None], 3, stride=1, padding=1)[0, 0]
    lo = -torch.nn.functional.max_pool2d(-part[None, None], 3, stride=1, padding=1)[0, 0]
    one_chart = ((hi == lo) & sel)[sel].numpy()
    away_from_seam = np.abs(uv[:, 0] - 0.5) < 0.47  # the texture wraps (REPEAT) at u = 0 = 1
    keep = one_chart & away_from_seam
    assert keep.sum() > 2000 and (keep & (uv[:, 1] < 1 / 3)).sum() > 300
    err = np.abs(rgb[sel].numpy()[:, :2] - uv)[keep]
    # 8-bit texels and 8-bit read-back, linear interpolation in between: within 2/255 of the exact UV.
    assert err.max() < 2.0 / 255, f"max |colour - uv| = {err.max() * 255:.2f}/255"


def test_lit_differs_from_flat_but_keeps_the_silhouette(synth):
    can = make_can(segments=32, texture_size=64)
    K = Intrinsics.from_fov(math.radians(40.0), 48, 48)
    w2c = invert_pose(synth.look_at(torch.tensor([0.2, -0.1, 0.12]), torch.zeros(3)))
    flat, m_flat, d_flat = synth.render_mesh(can, K, w2c, lighting="flat")
    lit, m_lit, d_lit = synth.render_mesh(can, K, w2c, lighting="lit")
    torch.testing.assert_close(m_lit, m_flat)
    torch.testing.assert_close(d_lit, d_flat)
    assert (lit - flat).abs()[m_flat > 0].mean() > 0.01
    assert lit.min() >= 0 and lit.max() <= 1


def test_render_views_cameras_aim_at_the_object(synth):
    can = make_can(segments=32, texture_size=64)
    can.apply_translation([0.01, -0.02, 0.05])  # off-origin, like the YCB scan
    views = synth.render_views(can, cameras=synth.ViewCameras(count=6, resolution=(40, 32), fov_deg=40.0, distance=0.3),
                               background=(0.0, 1.0, 0.0))
    assert views.images.shape == (6, 32, 40, 3) and views.masks.shape == (6, 32, 40)
    assert views.names[0] == "images/r_000.png" and len(views.names) == 6
    centre = torch.tensor(np.asarray(can.bounds).mean(0), dtype=torch.float32)
    for i in range(6):
        c2w = views.c2w[i]
        assert torch.linalg.norm(c2w[:3, 3] - centre) == pytest.approx(0.3, abs=1e-5)
        torch.testing.assert_close(c2w[:3, :3] @ c2w[:3, :3].T, torch.eye(3), atol=1e-5, rtol=0)
        uv, _ = project_points(views.intrinsics[i], invert_pose(c2w), centre)
        torch.testing.assert_close(uv, torch.tensor([20.0, 16.0]), atol=1e-3, rtol=0)
        assert views.masks[i].sum() > 20
        bg = views.images[i][views.masks[i] == 0]
        torch.testing.assert_close(bg, torch.tensor([0.0, 1.0, 0.0]).expand_as(bg))
    box = views.aabb
    assert torch.all(box[0] < centre) and torch.all(centre < box[1])


def test_fibonacci_directions_cover_the_sphere_and_poles_get_an_up_vector(synth):
    dirs = synth.fibonacci_directions(200, "sphere")
    torch.testing.assert_close(torch.linalg.norm(dirs, dim=-1), torch.ones(200, dtype=torch.float64))
    assert dirs.mean(0).norm() < 0.02
    assert torch.all(synth.fibonacci_directions(50, "hemisphere")[:, 2] > 0)
    pole = synth.look_at(torch.tensor([0.0, 0.0, 0.3]), torch.zeros(3))
    assert torch.isfinite(pole).all()
    torch.testing.assert_close(pole[:3, 2], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))


def test_bad_arguments_raise(synth):
    can = make_can(segments=8, texture_size=48)
    with pytest.raises(ValueError, match="inside the object's bounding sphere"):
        synth.render_views(can, cameras=synth.ViewCameras(count=2, resolution=(16, 16), distance=0.05))
    with pytest.raises(ValueError, match="lens distortion"):
        K = Intrinsics(fx=20.0, fy=20.0, cx=8.0, cy=8.0, width=16, height=16, distortion=(0.1, 0.0, 0.0, 0.0, 0.0))
        synth.render_mesh(can, K, invert_pose(synth.look_at(torch.tensor([0.3, 0.0, 0.0]), torch.zeros(3))))
    with pytest.raises(ValueError, match="no UV texture"):
        synth.render_mesh(trimesh.creation.box(), K_ODD, torch.eye(4))


def test_synthesised_dataset_round_trips_through_transforms_json(synth, tmp_path):
    from codesign.data.blender import load_transforms

    can = make_can(segments=24, texture_size=64)
    cameras = synth.ViewCameras(count=5, resolution=(24, 20), fov_deg=45.0, distance=0.35, layout="hemisphere", seed=2)
    kw = dict(cameras=cameras, background=(0.3, 0.6, 0.9))
    path = synth.synthesise_dataset(can, tmp_path / "ds", **kw)
    assert path.name == "transforms.json" and path.is_file()
    ref = synth.render_views(can, **kw)
    back = load_transforms(path)
    torch.testing.assert_close(back.c2w, ref.c2w, atol=1e-6, rtol=0)
    assert back.intrinsics == ref.intrinsics
    assert torch.equal(back.images, ref.images)
    assert torch.equal(back.masks, ref.masks)
    torch.testing.assert_close(back.depths, ref.depths, atol=1e-7, rtol=0)
    torch.testing.assert_close(back.aabb, ref.aabb)
    assert tuple(back.background) == pytest.approx(ref.background)


def test_ycb_can_renders_centred(synth, ycb_can):
    from codesign.data.procedural import load_mesh

    mesh = load_mesh(str(ycb_can / "textured.obj"))
    views = synth.render_views(mesh, cameras=synth.ViewCameras(count=3, resolution=(48, 48), distance=0.3))
    for m in views.masks:
        ys, xs = torch.nonzero(m, as_tuple=True)
        assert len(ys) > 100
        # The can's box centre is the image centre (aimed at), so its mask's centroid is near it.
        assert abs(xs.float().mean().item() + 0.5 - 24) < 3 and abs(ys.float().mean().item() + 0.5 - 24) < 3
