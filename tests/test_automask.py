"""Automatic masks made consistent across photos (codesign.data.automask): a stray patch of background that one
photo's GrabCut takes in is carved away by the others, and what one photo's mask misses is kept by the others."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cv2")

from codesign.data.automask import auto_masks, carve_hull, grabcut_mask, project_opencv  # noqa: E402

RES, F, RADIUS, DIST = 256, 320.0, 0.1, 0.5
K = np.array([[F, 0.0, RES / 2], [0.0, F, RES / 2], [0.0, 0.0, 1.0]])
NODIST = (0.0, 0.0, 0.0, 0.0)
BOX = np.array([[-0.15] * 3, [0.15] * 3])


def _cameras(n: int = 12) -> np.ndarray:
    """(n, 4, 4) OpenCV world-to-camera poses looking at the origin from DIST, on two rings."""
    out = []
    for k in range(n):
        az, el = 2 * np.pi * k / n, np.radians(15.0 if k % 2 else 50.0)
        c = DIST * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: camera axes in the world
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ c
        out.append(T)
    return np.stack(out)


def _silhouette(T: np.ndarray) -> np.ndarray:
    """Exact (RES, RES) mask of the sphere: pixel-centre rays that pass within RADIUS of the origin."""
    v, u = np.mgrid[:RES, :RES] + 0.5
    d = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    c = T[:3, 3]  # the sphere's centre in camera coordinates (world origin)
    along = d @ c
    return np.linalg.norm(d * along[..., None] - c, axis=-1) < RADIUS


def _projection(hull: np.ndarray, T: np.ndarray) -> np.ndarray:
    import cv2

    uv, z = project_opencv(K, NODIST, T, hull)
    u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (z > 0) & (u >= 0) & (u < RES) & (v >= 0) & (v < RES)
    m = np.zeros((RES, RES), np.uint8)
    m[v[ok], u[ok]] = 1
    return cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)) > 0


def _disc(cx: float, cy: float, r: float) -> np.ndarray:
    v, u = np.mgrid[:RES, :RES] + 0.5
    return (u - cx) ** 2 + (v - cy) ** 2 < r**2


def _outside_px(mask: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)


def _edge_point(mask: np.ndarray) -> tuple[float, float]:
    """The silhouette's rightmost pixel on its middle row."""
    row = RES // 2
    return float(np.nonzero(mask[row])[0].max()) + 0.5, row + 0.5


def test_carving_drops_one_photos_stray_patch_and_keeps_one_photos_miss():
    w2c = _cameras()
    exact = [_silhouette(T) for T in w2c]
    masks = [m.copy() for m in exact]
    ex, ey = _edge_point(exact[0])
    stray = _disc(ex + 8, ey, 10) & ~exact[0]  # background taken into photo 0, touching the object
    masks[0] |= stray
    ex, ey = _edge_point(exact[1])
    miss = _disc(ex, ey, 12) & exact[1]  # a bite out of photo 1's silhouette
    masks[1] &= ~miss
    hull, footprint = carve_hull(masks, K, NODIST, w2c, BOX)
    assert 0.5 < footprint < 3.0
    p0, p1 = _projection(hull, w2c[0]), _projection(hull, w2c[1])
    beyond = stray & (_outside_px(exact[0]) > 6)  # the hull's projection reaches a few px past the silhouette
    assert (p0 & beyond).sum() < 0.1 * beyond.sum()  # the others carve the patch
    assert (p1 & miss).sum() > 0.9 * miss.sum()  # the others keep what photo 1 missed
    for k in (0, 1, 5):  # and the hull's projection is the silhouette to within a few px
        p = _projection(hull, w2c[k])
        assert (exact[k] & ~p).sum() < 0.02 * exact[k].sum() and not (p & (_outside_px(exact[k]) > 6)).any()
    strict, _ = carve_hull(masks, K, NODIST, w2c, BOX, min_views=1)  # a strict intersection loses the bite
    assert (_projection(strict, w2c[1]) & miss).sum() < 0.5 * miss.sum()


def _photos(w2c: np.ndarray, seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """A red sphere on grey noise; photo 0 also shows a red patch of background touching the sphere."""
    rng = np.random.default_rng(seed)
    imgs, exact = [], []
    for k, T in enumerate(w2c):
        m = _silhouette(T)
        img = rng.integers(0, 90, (RES, RES, 3)).astype(np.uint8)
        img[m] = (np.array([210, 40, 40]) + rng.integers(0, 25, (int(m.sum()), 3))).astype(np.uint8)
        if k == 0:
            ex, ey = _edge_point(m)
            patch = _disc(ex + 8, ey, 11) & ~m
            img[patch] = (np.array([210, 40, 40]) + rng.integers(0, 25, (int(patch.sum()), 3))).astype(np.uint8)
        imgs.append(img)
        exact.append(m)
    g = np.random.default_rng(1)
    surface = g.normal(size=(300, 3))
    surface = RADIUS * surface / np.linalg.norm(surface, axis=1, keepdims=True)
    return imgs, exact, surface


def test_auto_masks_carve_a_patch_that_grabcut_alone_takes_in():
    w2c = _cameras()
    imgs, exact, surface = _photos(w2c)
    uv, z = project_opencv(K, NODIST, w2c[0], surface)
    alone = grabcut_mask(imgs[0], uv[z > 0])
    # The carved hull's projection reaches a few px past the silhouette (the carving margin and a voxel) and
    # GrabCut decides 3 px beyond that: the patch's part farther out than that is what the other photos remove.
    beyond = _outside_px(exact[0]) > 10
    assert (alone & beyond).sum() > 15  # GrabCut on photo 0 alone takes in the like-coloured patch
    masks = auto_masks(lambda k: imgs[k], K, NODIST, w2c, surface, lambda first: surface, lambda pts: BOX)
    assert len(masks) == len(w2c) and all(m.shape == (RES, RES) and m.dtype == bool for m in masks)
    assert not (masks[0] & beyond).any()  # the other photos carve it
    iou = [(m & e).sum() / (m | e).sum() for m, e in zip(masks, exact)]
    assert min(iou) > 0.9


def test_auto_masks_without_object_points_keep_the_first_masks():
    w2c = _cameras(4)
    imgs, _, surface = _photos(w2c)
    first = auto_masks(lambda k: imgs[k], K, NODIST, w2c, surface, lambda first: surface[:3], lambda pts: BOX)
    for k in range(4):
        uv, z = project_opencv(K, NODIST, w2c[k], surface)
        assert np.array_equal(first[k], grabcut_mask(imgs[k], uv[z > 0]))


def _antialiased_disc_photo(r: float, seed: int = 0, ss: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """A red disc of radius ``r`` px on grey noise, each pixel the mean of ``ss`` x ``ss`` samples (a camera's
    edge pixels mix object and background), and its exact mask (pixel centres inside the disc)."""
    rng = np.random.default_rng(seed)
    n = RES * ss
    v, u = (np.mgrid[:n, :n] + 0.5) / ss
    inside = (u - RES / 2) ** 2 + (v - RES / 2) ** 2 < r**2
    fg = np.array([200.0, 45.0, 40.0]) + rng.normal(0, 8, (RES, RES, 3)).repeat(ss, 0).repeat(ss, 1)
    bg = np.array([110.0, 110.0, 105.0]) + rng.normal(0, 12, (RES, RES, 3)).repeat(ss, 0).repeat(ss, 1)
    fine = np.where(inside[..., None], fg, bg)
    photo = fine.reshape(RES, ss, RES, ss, 3).mean((1, 3))
    return np.clip(photo, 0, 255).round().astype(np.uint8), _disc(RES / 2, RES / 2, r)


@pytest.mark.parametrize("off_px", [-1.2, 1.2])
def test_matting_puts_a_boundary_a_pixel_off_back_where_the_colours_say(off_px):
    """GrabCut's boundary sits a pixel in or out where the rim's colours meet like ones: the matted mask's edge
    follows the photo's pixel coverage instead."""
    pytest.importorskip("pymatting")
    from codesign.data.automask import matte_edges

    photo, exact = _antialiased_disc_photo(60.3)
    off = _disc(RES / 2, RES / 2, 60.3 + off_px)
    before = int((off ^ exact).sum())
    matted = matte_edges(photo, off)
    assert matted.dtype == bool and matted.shape == exact.shape
    assert before > 300  # a whole ring of ~380 pixels wrong
    assert int((matted ^ exact).sum()) < 0.15 * before
    assert int((matte_edges(photo, exact) ^ exact).sum()) < 0.15 * before  # and a right boundary stays put


def test_matting_leaves_masks_with_nothing_to_decide_alone():
    pytest.importorskip("pymatting")
    from codesign.data.automask import matte_edges

    photo, _ = _antialiased_disc_photo(40.0)
    empty, full = np.zeros((RES, RES), bool), np.ones((RES, RES), bool)
    assert not matte_edges(photo, empty).any() and matte_edges(photo, full).all()


def test_auto_masks_of_large_photos_are_segmented_downscaled_and_come_back_full_size_in_place():
    """Photos larger than ``work_size`` (a phone's) are segmented and carved on area-downscaled copies with the camera
    scaled to them; the masks come back at the photos' size and in place (within a fraction of a pixel)."""
    w2c = _cameras()
    _, exact, surface = _photos(w2c)
    imgs = []
    for e in exact:  # a red sphere on blue: GrabCut's own errors stay small
        img = np.empty(e.shape + (3,), np.uint8)
        img[:], img[e] = (40, 60, 200), (210, 40, 40)
        imgs.append(img)
    masks = auto_masks(lambda k: imgs[k], K, NODIST, w2c, surface, lambda first: surface, lambda pts: BOX,
                       work_size=RES // 4)  # segmented at 64 px
    assert all(m.shape == (RES, RES) and m.dtype == bool for m in masks)
    for m, e in zip(masks, exact):
        assert (m & e).sum() / (m | e).sum() > 0.9
        shift = np.argwhere(m).mean(0) - np.argwhere(e).mean(0)
        assert np.abs(shift).max() < 0.75, shift
