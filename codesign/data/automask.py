"""Automatic object masks for a posed capture: GrabCut per photo, made consistent across the photos in 3D.

GrabCut on one photo at a time errs where the object's colours meet like-coloured background: it takes in a
patch of the wall behind the object in one photo and drops a grey rim against a grey table in another. Those
errors are costly twice over: an object-only field trained on them grows floaters, and a held-out photo scored
on its own mask is charged for every pixel its mask has wrong. Silhouettes of one rigid object must agree, so
:func:`auto_masks` uses every photo's mask to check every other's:

1. **Seeds.** Each photo is segmented by :func:`grabcut_mask`: the convex hull of the sparse points near the
   object (projected), grown by 6 % of the image, is "probably object", the rest "surely background". The points
   these masks vote the object's then segment each photo again, each one also "surely object" (an object
   point projects inside the object's silhouette from every side, hidden or not), which keeps grey rims that
   the colour model alone drops.
2. **Carving** (:func:`carve_hull`). A voxel grid over the object's box; a voxel is carved when it projects
   more than ``margin`` px outside the masks of at least ``min_views`` photos. One photo's error cannot carve
   what the others keep, and a patch of background taken into one photo is carved by the others.
3. **Snapping.** Each photo's mask is segmented once more with a trimap from the carved hull's projection:
   farther than ``band`` px inside it "surely object", farther than ``band`` px outside "surely background",
   and in between GrabCut decides from the photo's colours (starting from the seeded mask). The result follows
   the photo's edges and agrees with the other photos.
4. **Matting the edge** (:func:`matte_edges`). GrabCut's smoothness term pulls a boundary a pixel in where the
   object's rim is coloured like what lies behind it (the can's grey rim on a grey table). Closed-form matting
   (Levin et al. 2008, :func:`pymatting.estimate_alpha_cf`) in a ``band``-px trimap about the boundary gives
   each edge pixel its coverage from the colours of its neighbourhood; a pixel is the object's where the
   coverage exceeds one half (its centre is covered), as a renderer's mask or a careful hand would mark it.

On the 64-photo room benchmark (``benchmarks/bench_scene.py capture``: the YCB can on a table, 256 px, ~9900
object pixels a photo) the pixels wrong against the renderer's exact masks fall from 257 to 156 a photo on
average with steps 1-3 (worst photo's IoU 0.897 -> 0.966; ``benchmarks/figures/automask.json``) and to 112 with
step 4 (IoU 0.972; 145 -> 115 on a second capture). The object-only field trained 300 s on them scores 23.8 ->
24.4 dB held-out object PSNR on the automatic held-out masks, 26.3 on the exact masks
(``benchmarks/figures/automask_matting.json``). What was left there is mostly the can's bottom rim against the
table, missed in every photo alike, so no photo can restore it. A third capture's masks are 128.6 px wrong a
photo, more of it extra pixels (79.0) than missed ones (49.6, 37 of them at the bottom), and 0.5
is the best coverage threshold for them (0.4 / 0.6 / 0.7: 140 / 129 / 139; ``automask_edge_s20.json``).

**Large photos.** GrabCut's cost grows with the pixel count (one call: 2.5 s on a 1024 px photo here, 79 s on
a 4096 px one; three calls a photo), and the pixel-sized constants above were set on 256 px photos. Photos whose
longest side exceeds :data:`WORK_SIZE` therefore go through steps 1-3 on an area-downscaled copy (the camera
scaled with it), and the snapped mask is upsampled smoothly to the photo's size. Step 4 is left out there: on
the room capture at 1024 px (64 photos), matting the downscaled masks or the upsampled ones added wrong pixels
(2464 or 2034 a photo, against 1733 without; these three before a fix of the scaled camera). That capture's
masks take 96 s and are 1730 px wrong a photo (1345 extra, 385 missed), against 503 s and 3167 (3140 extra)
when made at full size, and the object-only field trained on them at ``--downscale 4`` scores 26.4 dB
held-out object PSNR on the exact masks, against 24.0; at 4096 px (the same photos upsampled, 16 MP) they
take 159 s and 1.9 GB of memory (``benchmarks/figures/automask_large.json``).

Cameras here are OpenCV's (``K`` 3x3, ``dist`` = k1, k2, p1, p2, world-to-camera ``w2c`` 4x4), as COLMAP
gives them; points are NumPy (M, 3).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

__all__ = ["project_opencv", "grabcut_mask", "carve_hull", "matte_edges", "auto_masks", "HULL_DILATE", "WORK_SIZE"]

HULL_DILATE = 0.06
"""Growth of the projected points' convex hull (fraction of max(H, W)) marked "probably object"."""
_MARGIN_PX = 2.0  # a voxel is carved by photos whose mask it misses by more than this (px) ...
_MIN_VIEWS = 2  # ... in at least this many photos
_VOXEL_PX = 2.0  # voxel side: this many pixels at the median camera distance ...
_MAX_VOXELS = 2_000_000  # ... or coarser, so the grid stays this small
_BAND_PX = 3  # half-width of the trimap's undecided band about the carved hull's projection (5 inside: worse)
_SEED_PX = 1  # a seed point marks its pixel and the pixels this near it "surely object" (0: worse)
_MIN_HULL_PX = 16  # a photo where the hull covers fewer pixels keeps its seeded mask
_MATTE_BAND_PX = 3  # matting's undecided band: this many px either side of the boundary (2, 4: worse)
WORK_SIZE = 512
"""Longest side (px) at which :func:`auto_masks` segments and carves: larger photos (a phone's 12 MP) are segmented
on an area-downscaled copy and the masks upsampled (module doc, "Large photos"; at 1024 px, 512 gave 1730 wrong
pixels a photo, 256 gave 3969 before a fix of the scaled camera; ``automask_large.json``)."""


def project_opencv(K: np.ndarray, dist: Sequence[float], w2c: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV-axis projection of world points (M, 3) with k1, k2, p1, p2: pixels (M, 2) and depth z (M,)."""
    pc = pts @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    zs = np.where(np.abs(z) > 1e-12, z, 1e-12)  # guarded divisor: points at the camera centre are dropped by z > 0
    x, y = pc[:, 0] / zs, pc[:, 1] / zs
    k1, k2, p1, p2 = dist
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * k2)
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    uv = np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)
    return uv, z


def _pixels(uv: np.ndarray, z: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u, v = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    ok = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return u, v, ok


def _grabcut(image: np.ndarray, trimap: np.ndarray, iterations: int) -> np.ndarray | None:
    """GrabCut from an initial label map; the largest connected object component, or None where it cannot run."""
    import cv2

    gc = trimap.copy()
    fg_init = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    if not fg_init.any() or fg_init.all():
        return None
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(0)  # GrabCut's k-means start draws from OpenCV's global generator: the same mask on every call
    try:
        cv2.grabCut(np.ascontiguousarray(image[..., ::-1]), gc, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    except cv2.error:  # a label class with too few pixels for its colour model
        return None
    fg = ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    if n <= 1:
        return np.zeros(fg.shape, dtype=bool)
    return labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


def grabcut_mask(image: np.ndarray, points_uv: np.ndarray, *, dilate: float = HULL_DILATE, iterations: int = 5,
                 seed_points: bool = False) -> np.ndarray:
    """Object mask (H, W) bool from an image and the object's projected sparse points, by GrabCut.

    Args:
        image: (H, W, 3) uint8 RGB.
        points_uv: (M, 2) pixel positions of the object's points (M >= 3 inside the image, else all False).
        dilate: the convex hull is grown by ``dilate * max(H, W)`` px: inside = "probably object", outside =
            "surely background" (GrabCut then separates the object from the background inside the hull).
        iterations: GrabCut iterations.
        seed_points: also mark each point's pixel and its neighbours "surely object" (for points known to lie
            on the object; not for points merely near it): :data:`_SEED_PX`.
    """
    import cv2

    h, w = image.shape[:2]
    inside = (points_uv[:, 0] >= 0) & (points_uv[:, 0] < w) & (points_uv[:, 1] >= 0) & (points_uv[:, 1] < h)
    pts = points_uv[inside]
    if len(pts) < 3:
        return np.zeros((h, w), dtype=bool)
    hull = cv2.convexHull(pts.astype(np.float32)).astype(np.int32)
    region = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(region, hull, 1)
    r = max(1, int(round(dilate * max(h, w))))
    grown = cv2.dilate(region, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    gc = np.where(grown > 0, cv2.GC_PR_FGD, cv2.GC_BGD).astype(np.uint8)
    if (gc == cv2.GC_BGD).sum() == 0:  # hull covers the frame: GrabCut needs background samples
        gc[[0, -1], :] = cv2.GC_BGD
        gc[:, [0, -1]] = cv2.GC_BGD
    if seed_points:
        u, v = np.floor(pts[:, 0]).astype(np.int64), np.floor(pts[:, 1]).astype(np.int64)
        seeds = np.zeros((h, w), np.uint8)
        seeds[v, u] = 1
        gc[cv2.dilate(seeds, np.ones((2 * _SEED_PX + 1,) * 2, np.uint8)) > 0] = cv2.GC_FGD
    out = _grabcut(image, gc, iterations)
    return np.zeros((h, w), dtype=bool) if out is None else out


def carve_hull(masks: Sequence[np.ndarray], K: np.ndarray, dist: Sequence[float], w2c: np.ndarray, box: np.ndarray,
               *, margin_px: float = _MARGIN_PX, min_views: int = _MIN_VIEWS) -> tuple[np.ndarray, float]:
    """The voxels of ``box`` (2, 3) that the masks agree are the object's.

    A voxel is carved when its centre projects more than ``margin_px`` outside the masks of at least
    ``min_views`` photos (photos it projects out of frame or behind say nothing). The voxel side is
    :data:`_VOXEL_PX` pixels at the cameras' median distance to the box, coarser where the grid would exceed
    :data:`_MAX_VOXELS`, and the margin is at least the voxel's footprint.

    Args:
        masks: N (H, W) bool masks; ``w2c``: (N, 4, 4) OpenCV world-to-camera poses of the same photos.

    Returns:
        the kept voxel centres (M, 3) and a voxel's footprint in pixels at the median camera distance.
    """
    import cv2

    centres = np.linalg.inv(w2c)[:, :3, 3]
    dmed = float(np.median(np.linalg.norm(centres - box.mean(0), axis=1)))
    extent = np.maximum(box[1] - box[0], 1e-9)
    side = max(_VOXEL_PX * dmed / float(K[0, 0]), float(np.cbrt(np.prod(extent) / _MAX_VOXELS)))
    n = np.maximum(1, np.ceil(extent / side).astype(np.int64))
    axes = [box[0, i] + (np.arange(n[i]) + 0.5) * side for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    margin = max(margin_px, side * float(K[0, 0]) / dmed)
    carved = np.zeros(len(pts), np.int32)
    for m, T in zip(masks, w2c):
        outside = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 3)  # px to the mask (0 inside)
        u, v, ok = _pixels(*project_opencv(K, dist, T.astype(np.float32), pts), *m.shape)
        far = np.zeros(len(pts), bool)
        far[ok] = outside[v[ok], u[ok]] > margin
        carved += far
    return pts[carved < min_views].astype(np.float64), side * float(K[0, 0]) / dmed


def matte_edges(image: np.ndarray, mask: np.ndarray, *, band: int = _MATTE_BAND_PX, threshold: float = 0.5,
                sure_object: np.ndarray | None = None, sure_background: np.ndarray | None = None) -> np.ndarray:
    """``mask`` (H, W) bool with its boundary re-decided by closed-form matting (module doc, step 4).

    Pixels farther than ``band`` px inside the mask stay the object's, farther than ``band`` px outside stay
    background; in between, a pixel is the object's where its estimated coverage exceeds ``threshold``. A mask
    that is empty, fills the frame or leaves no undecided band comes back unchanged.

    Args:
        image: (H, W, 3) uint8 RGB.
        mask: (H, W) bool, e.g. GrabCut's.
        sure_object, sure_background: optional (H, W) bool pixels decided already (the carved hull's trimap):
            matting neither drops the first nor takes in the second, so a like-coloured patch of background
            that the other photos carved away stays out.
    """
    import cv2
    from pymatting import estimate_alpha_cf

    if not mask.any() or mask.all():
        return mask
    m8 = mask.astype(np.uint8)
    se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band + 1, 2 * band + 1))
    trimap = np.full(mask.shape, 0.5)
    trimap[cv2.erode(m8, se) > 0] = 1.0
    trimap[cv2.dilate(m8, se) == 0] = 0.0
    if sure_object is not None:
        trimap[sure_object & mask] = 1.0
    if sure_background is not None:
        trimap[sure_background & ~mask] = 0.0
    if not ((trimap == 1.0).any() and (trimap == 0.0).any()):
        return mask
    ys, xs = np.nonzero(trimap > 0)  # matte the object's neighbourhood only (seconds → tens of milliseconds)
    pad = 2 * band + 2
    y0, x0 = max(int(ys.min()) - pad, 0), max(int(xs.min()) - pad, 0)
    y1, x1 = int(ys.max()) + pad + 1, int(xs.max()) + pad + 1
    crop = np.ascontiguousarray(image[y0:y1, x0:x1], dtype=np.float64) / 255.0
    alpha = estimate_alpha_cf(crop, trimap[y0:y1, x0:x1])
    out = mask.copy()
    undecided = trimap[y0:y1, x0:x1] == 0.5
    out[y0:y1, x0:x1][undecided] = alpha[undecided] > threshold
    return out


def auto_masks(load_image: Callable[[int], np.ndarray], K: np.ndarray, dist: Sequence[float], w2c: np.ndarray,
               near_points: np.ndarray, object_points: Callable[[list[np.ndarray]], np.ndarray],
               box: Callable[[np.ndarray], np.ndarray], *, progress: Callable = iter,
               work_size: int = WORK_SIZE) -> list[np.ndarray]:
    """Masks for posed photos, consistent across them (see the module doc).

    Args:
        load_image: view index -> (H, W, 3) uint8 RGB (read when needed: photos are not all held at once).
        K, dist, w2c: the shared camera and the photos' (N, 4, 4) OpenCV world-to-camera poses.
        near_points: (M, 3) sparse points near the object (seeding the first masks; may include a little table).
        object_points: first masks -> the sparse points that lie on the object (voted by the masks).
        box: object points -> the object's (2, 3) box, the carving grid's extent.
        progress: wraps each pass's view loop (a progress bar).
        work_size: photos whose longest side exceeds this are segmented and carved downscaled to this size, their
            masks upsampled to the photos' (module doc, "Large photos").

    Returns:
        N (H, W) bool masks: the first GrabCut's alone where too few object points are found to carve.
    """
    import cv2

    n_views = len(w2c)
    h_full, w_full = load_image(0).shape[:2]
    scale = min(1.0, float(work_size) / max(h_full, w_full))
    if scale < 1.0:  # steps 1-3 on area-downscaled copies, the camera scaled with them
        w_work, h_work = max(1, round(w_full * scale)), max(1, round(h_full * scale))
        sx, sy = w_work / w_full, h_work / h_full
        K_work = np.array(K, dtype=np.float64)
        K_work[0, 0], K_work[1, 1] = K[0, 0] * sx, K[1, 1] * sy
        K_work[0, 2], K_work[1, 2] = K[0, 2] * sx, K[1, 2] * sy  # pixel corners at integers (COLMAP's, _pixels')

        def shrink(image: np.ndarray) -> np.ndarray:
            return cv2.resize(image, (w_work, h_work), interpolation=cv2.INTER_AREA)

        def full(m: np.ndarray) -> np.ndarray:
            return cv2.resize(m.astype(np.uint8), (w_full, h_full), interpolation=cv2.INTER_NEAREST) > 0
    else:
        K_work = K

        def shrink(image: np.ndarray) -> np.ndarray:
            return image

        def full(m: np.ndarray) -> np.ndarray:
            return m

    def segment_all(points: np.ndarray, seed: bool) -> list[np.ndarray]:
        out = []
        for k in progress(range(n_views)):
            uv, z = project_opencv(K_work, dist, w2c[k], points)
            out.append(grabcut_mask(shrink(load_image(k)), uv[z > 0], seed_points=seed))
        return out

    first = segment_all(near_points, False)
    obj = object_points([full(m) for m in first])
    if len(obj) < 4:
        return [full(m) for m in first]
    masks = segment_all(obj, True)
    hull, footprint = carve_hull(masks, K_work, dist, w2c, box(obj))
    band = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * _BAND_PX + 1, 2 * _BAND_PX + 1))
    r = max(1, int(np.ceil(footprint)))  # closes the gaps between the projected voxel centres
    close = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    out = []
    for k in progress(range(n_views)):
        h, w = masks[k].shape
        u, v, ok = _pixels(*project_opencv(K_work, dist, w2c[k], hull), h, w)
        proj = np.zeros((h, w), np.uint8)
        proj[v[ok], u[ok]] = 1
        proj = cv2.morphologyEx(proj, cv2.MORPH_CLOSE, close)
        if int(proj.sum()) < _MIN_HULL_PX:
            out.append(full(masks[k]))
            continue
        trimap = np.where(masks[k], cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
        trimap[cv2.erode(proj, band) > 0] = cv2.GC_FGD
        trimap[cv2.dilate(proj, band) == 0] = cv2.GC_BGD
        image = load_image(k)
        snapped = _grabcut(shrink(image), trimap, 5)
        snapped = masks[k] if snapped is None else snapped
        if scale < 1.0:  # the edge as segmented downscaled, upsampled smoothly (matting it there adds errors)
            out.append(cv2.resize(snapped.astype(np.float32), (w_full, h_full), interpolation=cv2.INTER_LINEAR) > 0.5)
        else:
            out.append(matte_edges(image, snapped, sure_object=trimap == cv2.GC_FGD,
                                   sure_background=trimap == cv2.GC_BGD))
    return out
