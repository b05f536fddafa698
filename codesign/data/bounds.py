"""Scene bounds of a capture: the axis-aligned box the field lives in, read from the data or estimated.

Every capture format that carries a bound has a reader here (all boxes are ``[[xmin, ymin, zmin], [xmax, ymax,
zmax]]`` in the dataset's world frame, the frame of its camera-to-world poses, in its units):

* :func:`box_from_aabb` — a ``transforms.json`` ``aabb`` key (this project's datasets, ``photos2dataset``);
* :func:`box_from_scene_box` — a ``scene_box`` key: sdfstudio / nerfstudio's ``{"aabb": [[min], [max]], ...}``
  (its ``near``, ``far``, ``radius``... are ignored) or a bare ``[[min], [max]]``;
* :func:`box_from_instant_ngp` — instant-ngp's ``aabb_scale`` (with its ``scale``, default 0.33, and ``offset``,
  default ``[0.5, 0.5, 0.5]``). instant-ngp maps a dataset point ``p`` to ``q = p * scale + offset`` (and then
  cycles the axes, ``xyz <- yzx``, which leaves a cube centred at ``(0.5, 0.5, 0.5)`` unchanged) and marches
  rays through the cube of side ``aabb_scale`` centred at ``(0.5, 0.5, 0.5)`` in ``q`` (``aabb_scale = 1``:
  its unit cube ``[0, 1]^3``). In the dataset's frame that is, per axis ``i``,
  ``[(0.5 - aabb_scale / 2 - offset_i) / scale, (0.5 + aabb_scale / 2 - offset_i) / scale]``: with the
  defaults the cube ``[-1.515, 1.515]^3 * aabb_scale`` about the origin. A file with ``scale`` or ``offset``
  but no ``aabb_scale`` gets instant-ngp's default ``aabb_scale = 1``;
* :func:`box_from_nerfstudio` — nerfstudio's dataparser transform (the ``transform`` (3x4) and ``scale`` keys
  of its ``dataparser_transforms.json``: ``x_ns = scale * (transform @ [x, 1])``) with its region of interest
  ``[-scene_scale, scene_scale]^3`` in ``x_ns`` (``scene_scale`` key, nerfstudio's default 1): the smallest
  axis-aligned box in the dataset's frame that holds that (rotated) cube;
* :func:`box_from_near_far` — LLFF's per-image near/far depth bounds (``poses_bounds.npy``): the box of every
  camera's frustum between its near and far depth.

Without any of them, :func:`estimate_box` estimates one: from the structure-from-motion points when there are
some (:func:`read_sfm_points`: COLMAP's ``sparse/points3D.bin`` / ``.txt`` as ``photos2dataset`` writes it,
or nerfstudio's ``ply_file_path`` point cloud), else from the cameras alone (:func:`box_from_cameras`: a cube
about the point all optical axes pass nearest to, as large as the views' frusta are wide there).

:func:`resolve_scene_box` is what ``codesign train DATASET`` runs: the box a loader read (``ViewDataset.aabb``
with ``aabb_source``), else the first bound the files beside the dataset carry, else the estimate; then
:func:`check_cameras_see_box`: a box no camera looks at is an :class:`~codesign.errors.InputError` naming the
likely cause (poses in OpenCV axes, world-to-camera poses, a box in other units).

Example:
    >>> box = box_from_instant_ngp({"aabb_scale": 2, "scale": 0.5, "offset": [0.5, 0.5, 0.5]}, "t.json")
    >>> box.tolist()
    [[-2.0, -2.0, -2.0], [2.0, 2.0, 2.0]]
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from codesign.errors import InputError
from codesign.data.colmap_model import find_model, model_files, read_points3d
from codesign.geometry.camera import Intrinsics

__all__ = [
    "SceneBox",
    "box_from_aabb",
    "box_from_scene_box",
    "box_from_instant_ngp",
    "box_from_nerfstudio",
    "box_from_transforms",
    "box_from_near_far",
    "focus_point",
    "box_from_cameras",
    "box_from_points",
    "read_sfm_points",
    "colmap_to_dataset",
    "estimate_box",
    "cameras_seeing_box",
    "check_cameras_see_box",
    "resolve_scene_box",
    "NDC_BOX",
]

NGP_SCALE, NGP_OFFSET = 0.33, (0.5, 0.5, 0.5)  # instant-ngp's defaults (docs/nerf_dataset_tips.md)
NDC_BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
_PAD = 0.10  # share of the largest side added on every side of a box estimated from points (as photos2dataset)
_PCT = (1.0, 99.0)  # per-axis percentiles of the points that bound it (drops stray triangulations)
_MIN_POINTS = 20  # fewer usable SfM points: estimate from the cameras alone
_SEEN_SHARE = 0.25  # a point counts as the scene's when at least this share of the cameras sees it


@dataclass(frozen=True)
class SceneBox:
    """A scene box and where it came from.

    Attributes:
        aabb: (2, 3) float32 ``[min, max]`` in the dataset's world frame.
        source: what gave it, e.g. ``"transforms.json 'aabb'"`` or ``"estimated from 64 cameras (none in the
            file)"``; the end of :meth:`describe`'s line.
    """

    aabb: Float[Tensor, "2 3"]
    source: str

    def describe(self) -> str:
        """One line: ``scene box [-0.3..0.3]^3 from transforms.json 'aabb'`` (a cube) or per axis."""
        return f"scene box {format_box(self.aabb)} {self.source}"

    def as_metrics(self) -> dict[str, Any]:
        """Flat metrics: ``scene_box.min``, ``scene_box.max`` (lists) and ``scene_box.source``."""
        return {"scene_box.min": [float(v) for v in self.aabb[0]], "scene_box.max": [float(v) for v in self.aabb[1]],
                "scene_box.source": self.source}


def format_box(aabb: Tensor | np.ndarray) -> str:
    """``[-0.3..0.3]^3`` for a cube centred at the origin, else ``[x0..x1] x [y0..y1] x [z0..z1]`` (3 digits)."""
    a = np.asarray(aabb, dtype=np.float64)
    g = lambda v: f"{v:.3g}"  # noqa: E731
    sides = [f"[{g(lo)}..{g(hi)}]" for lo, hi in zip(a[0], a[1])]
    if len(set(sides)) == 1:
        return f"{sides[0]}^3"
    return " x ".join(sides)


def _as_box(value: Any, where: str, key: str) -> Tensor:
    try:
        box = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        box = None
    if box is None or box.shape != (2, 3) or not np.isfinite(box).all() or (box[0] > box[1]).any():
        raise InputError(f"{where}: '{key}' must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min <= max, "
                         f"got {value!r}")
    if (box[0] == box[1]).any():
        raise InputError(f"{where}: '{key}' {value!r} is flat (min == max on some axis); give the scene's extent")
    return torch.from_numpy(box).float()


def _number(meta: dict, key: str, where: str, default: float | None = None) -> float | None:
    v = meta.get(key, default)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"{where}: '{key}' must be a finite number, got {v!r}")
    return float(v)


# ---------------------------------------------------------------------------------------------- bounds a file carries


def box_from_aabb(value: Any, where: str) -> Tensor:
    """The ``aabb`` key, ``[[min], [max]]``, as a (2, 3) box; a malformed one is an :class:`InputError`."""
    return _as_box(value, where, "aabb")


def box_from_scene_box(value: Any, where: str) -> Tensor:
    """The ``scene_box`` key: sdfstudio / nerfstudio ``{"aabb": [[min], [max]], ...}`` or a bare ``[[min], [max]]``."""
    if isinstance(value, dict):
        if "aabb" not in value:
            raise InputError(f"{where}: 'scene_box' is an object without 'aabb'; give scene_box.aabb = [[min], [max]]")
        return _as_box(value["aabb"], where, "scene_box.aabb")
    return _as_box(value, where, "scene_box")


def box_from_instant_ngp(meta: dict, where: str) -> Tensor | None:
    """instant-ngp's box (``aabb_scale``, ``scale``, ``offset``; the convention in the module doc), or None
    when the file has none of those keys."""
    if not any(k in meta for k in ("aabb_scale", "scale", "offset")) or "transform" in meta:
        return None
    a = _number(meta, "aabb_scale", where, 1.0)
    s = _number(meta, "scale", where, NGP_SCALE)
    if not (a > 0 and s > 0):  # type: ignore[operator]
        raise InputError(f"{where}: instant-ngp's 'aabb_scale' and 'scale' must be > 0, got {a:g} and {s:g}")
    off = meta.get("offset", list(NGP_OFFSET))
    try:
        off = np.asarray(off, dtype=np.float64)
    except (TypeError, ValueError):
        off = None
    if off is None or off.shape != (3,) or not np.isfinite(off).all():
        raise InputError(f"{where}: instant-ngp's 'offset' must be 3 numbers, got {meta.get('offset')!r}")
    lo = (0.5 - a / 2.0 - off) / s  # type: ignore[operator]
    hi = (0.5 + a / 2.0 - off) / s  # type: ignore[operator]
    return torch.from_numpy(np.stack([lo, hi])).float()


def box_from_nerfstudio(meta: dict, where: str) -> Tensor | None:
    """nerfstudio's region of interest mapped back to the dataset's frame (module doc), or None without a
    ``transform`` key."""
    if "transform" not in meta:
        return None
    try:
        T = np.asarray(meta["transform"], dtype=np.float64)
    except (TypeError, ValueError):
        T = None
    if T is None or T.shape not in ((3, 4), (4, 4)) or not np.isfinite(T).all():
        raise InputError(f"{where}: nerfstudio's 'transform' must be a 3x4 (or 4x4) matrix, got {meta['transform']!r}")
    s = _number(meta, "scale", where, 1.0)
    r = _number(meta, "scene_scale", where, 1.0)
    if not (s > 0 and r > 0):  # type: ignore[operator]
        raise InputError(f"{where}: nerfstudio's 'scale' and 'scene_scale' must be > 0, got {s:g} and {r:g}")
    A, b = T[:3, :3], T[:3, 3]
    if abs(abs(np.linalg.det(A)) - 1.0) > 1e-3:
        raise InputError(f"{where}: nerfstudio's 'transform' must be a rotation and a translation (|det| = "
                         f"{abs(np.linalg.det(A)):.3g}, expected 1)")
    # x = A^T (x_ns / s - b): the cube's centre and, per axis, the half-extent of the rotated cube.
    centre = -A.T @ b
    half = np.abs(A.T).sum(axis=1) * (r / s)  # type: ignore[operator]
    return torch.from_numpy(np.stack([centre - half, centre + half])).float()


def box_from_transforms(meta: dict, where: str, name: str = "transforms.json") -> SceneBox | None:
    """The first bound a transforms-style json carries: ``aabb``, ``scene_box``, instant-ngp's ``aabb_scale``
    (``scale`` / ``offset``), nerfstudio's ``transform`` / ``scale``; None when it carries none."""
    if meta.get("aabb") is not None:
        return SceneBox(box_from_aabb(meta["aabb"], where), f"from {name} 'aabb'")
    if meta.get("scene_box") is not None:
        return SceneBox(box_from_scene_box(meta["scene_box"], where), f"from {name} 'scene_box'")
    ngp = box_from_instant_ngp(meta, where)
    if ngp is not None:
        keys = "/".join(k for k in ("aabb_scale", "scale", "offset") if k in meta)
        return SceneBox(ngp, f"from {name} '{keys}' (instant-ngp: cube of side aabb_scale about (0.5, 0.5, 0.5) "
                             f"in its scaled frame)")
    ns = box_from_nerfstudio(meta, where)
    if ns is not None:
        return SceneBox(ns, f"from {name} 'transform'/'scale' (nerfstudio: [-scene_scale, scene_scale]^3 in its "
                            f"normalised frame)")
    return None


def _corner_dirs(K: Intrinsics) -> np.ndarray:
    """(4, 3) camera-frame (OpenGL) directions through the image corners, at depth 1 (z = -1)."""
    u = np.array([0.0, K.width, 0.0, K.width])
    v = np.array([0.0, 0.0, K.height, K.height])
    return np.stack([(u - K.cx) / K.fx, -(v - K.cy) / K.fy, -np.ones(4)], axis=-1)


def box_from_near_far(c2w: Tensor | np.ndarray, intrinsics: Sequence[Intrinsics],
                      near_far: Tensor | np.ndarray) -> Tensor:
    """The box of every camera's frustum between its near and far z-depth (LLFF's ``poses_bounds.npy``).

    Args:
        c2w: (N, 4, 4) camera-to-world poses, OpenGL axes.
        intrinsics: one per camera.
        near_far: (N, 2) near and far depth bounds per camera, 0 < near <= far.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    nf = np.asarray(near_far, dtype=np.float64)
    pts = []
    for T, K, (near, far) in zip(c2w, intrinsics, nf):
        d = _corner_dirs(K)
        for z in (near, far):
            pts.append((d * z) @ T[:3, :3].T + T[:3, 3])
    p = np.concatenate(pts)
    return torch.from_numpy(np.stack([p.min(0), p.max(0)])).float()


# ----------------------------------------------------------------------------------------------------- estimates


def focus_point(c2w: Tensor | np.ndarray) -> tuple[np.ndarray, float]:
    """The least-squares point nearest to every camera's optical axis (N, 4, 4 OpenGL c2w: the axis is -z),
    and how well the axes pin it: the smallest eigenvalue of ``mean (I - a a^T)`` (0: all axes parallel,
    2/3: axes from every direction)."""
    c2w = np.asarray(c2w, dtype=np.float64)
    c, a = c2w[:, :3, 3], -c2w[:, :3, 2]
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    P = np.eye(3)[None] - a[:, :, None] * a[:, None, :]
    A, b = P.sum(0), (P @ c[:, :, None]).sum(0)[:, 0]
    return np.linalg.lstsq(A, b, rcond=None)[0], float(np.linalg.eigvalsh(A / len(c2w))[0])


def _half_fov_tan(K: Intrinsics) -> float:
    """tan of the narrower half field of view of a camera."""
    return min(min(K.cx, K.width - K.cx) / K.fx, min(K.cy, K.height - K.cy) / K.fy)


def box_from_cameras(c2w: Tensor | np.ndarray, intrinsics: Sequence[Intrinsics], where: str = "the capture") -> Tensor:
    """A cube about :func:`focus_point` of half-side ``r = median_i(d_i sin θ_i)``: the sphere a camera at
    distance ``d_i`` sees whole within its narrower half field of view ``θ_i``, i.e. what an object that
    fills the typical view needs; capped at 0.8 x the nearest camera's distance so no camera is inside.

    Raises :class:`InputError` when the optical axes are (nearly) parallel (a forward-facing capture: there is
    no common point to centre a box on) or the point lies behind every camera (cameras looking away).
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    p, conditioning = focus_point(c2w)
    n = len(c2w)
    if n < 2 or conditioning < 1e-3:
        raise InputError(f"{where}: the {n} cameras' optical axes are (nearly) parallel, so there is no point they "
                         "all look at to centre a scene box on; give the box ('aabb': [[min], [max]] in "
                         "transforms.json) or, for a forward-facing capture, train on its LLFF folder (NDC)")
    c, a = c2w[:, :3, 3], -c2w[:, :3, 2]
    ahead = np.einsum("ij,ij->i", p[None] - c, a)
    if not (ahead > 0).any():
        raise InputError(f"{where}: the point nearest to all {n} cameras' optical axes is behind every camera, so "
                         "the cameras look away from each other; the poses are probably in OpenCV axes (camera "
                         "looks down +z: flip the y and z columns) or world-to-camera (invert them)")
    d = np.linalg.norm(c - p, axis=1)
    sin_t = np.array([math.sin(math.atan(_half_fov_tan(K))) for K in intrinsics])
    r = min(float(np.median(d * sin_t)), 0.8 * float(d.min()))
    if not r > 0:
        raise InputError(f"{where}: a camera sits at the point all cameras look at; give the box ('aabb')")
    return torch.from_numpy(np.stack([p - r, p + r])).float()


def _project(points: np.ndarray, c2w: np.ndarray, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) world points -> pixels (M, 2) and depth in front of the camera (M,; > 0 in front), OpenGL c2w."""
    R, t = c2w[:3, :3], c2w[:3, 3]
    x = (points - t) @ R  # camera frame
    z = -x[:, 2]
    zs = np.where(z > 1e-12, z, 1e-12)
    u = K.fx * x[:, 0] / zs + K.cx
    v = -K.fy * x[:, 1] / zs + K.cy
    return np.stack([u, v], axis=-1), z


def _seen_by(points: np.ndarray, c2w: np.ndarray, intrinsics: Sequence[Intrinsics]) -> np.ndarray:
    """(M,) how many cameras see each point (in front, inside the image)."""
    count = np.zeros(len(points), dtype=np.int64)
    for T, K in zip(c2w, intrinsics):
        uv, z = _project(points, T, K)
        count += (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= K.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= K.height)
    return count


def box_from_points(points: np.ndarray, c2w: Tensor | np.ndarray, intrinsics: Sequence[Intrinsics],
                    near: Tensor | None = None) -> tuple[Tensor, int] | None:
    """A box from structure-from-motion points (M, 3) in the dataset's frame: the points that at least a
    quarter of the cameras see (and, given ``near``, a (2, 3) region such as :func:`box_from_cameras` grown
    1.5x, that lie in it), their 1st..99th percentiles per axis padded by 10 % of the largest side.

    Returns (box, number of points used), or None with fewer than 20 such points.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if near is not None:
        lo, hi = np.asarray(near, dtype=np.float64)
        mid, half = (lo + hi) / 2, (hi - lo) / 2 * 1.5
        pts = pts[(np.abs(pts - mid) <= half).all(axis=1)]
    if len(pts) == 0:
        return None
    pts = pts[_seen_by(pts, c2w, intrinsics) >= max(1, math.ceil(_SEEN_SHARE * len(c2w)))]
    if len(pts) < _MIN_POINTS:
        return None
    lo, hi = np.percentile(pts, _PCT[0], axis=0), np.percentile(pts, _PCT[1], axis=0)
    pad = _PAD * float(np.max(hi - lo))
    if not pad > 0:
        return None
    return torch.from_numpy(np.stack([lo - pad, hi + pad])).float(), int(len(pts))


def colmap_to_dataset(meta: dict, where: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(A, b) with ``x_dataset = A x_colmap + b`` from ``sfm_normalisation`` (photos2dataset: ``scale (x -
    centre)``) or nerfstudio's ``applied_transform`` (3x4), or None when the json records neither."""
    norm = meta.get("sfm_normalisation")
    if isinstance(norm, dict) and "centre" in norm and "scale" in norm:
        try:
            c, s = np.asarray(norm["centre"], dtype=np.float64), float(norm["scale"])
        except (TypeError, ValueError):
            raise InputError(f"{where}: 'sfm_normalisation' must hold 'centre' (3 numbers) and 'scale'") from None
        return s * np.eye(3), -s * c
    if meta.get("applied_transform") is not None:
        try:
            T = np.asarray(meta["applied_transform"], dtype=np.float64)
        except (TypeError, ValueError):
            T = None
        if T is None or T.shape not in ((3, 4), (4, 4)):
            raise InputError(f"{where}: 'applied_transform' must be a 3x4 matrix")
        return T[:3, :3], T[:3, 3]
    return None


def read_sfm_points(folder: Path, meta: dict | None = None, where: str = "") -> tuple[np.ndarray, str] | None:
    """Structure-from-motion points of a dataset folder in the dataset's frame, and where they came from.

    Looks for nerfstudio's ``ply_file_path`` (the json's key; its points are in the json's frame), then
    COLMAP's ``sparse/points3D.bin`` / ``.txt`` (also ``sparse/0/``), which ``photos2dataset`` writes in
    COLMAP's frame and maps to the dataset's with ``sfm_normalisation`` (nerfstudio: ``applied_transform``;
    neither: the frames are taken to be the same). None when there are no points.
    """
    meta = meta or {}
    where = where or str(folder)
    if meta.get("ply_file_path"):
        ply = folder / str(meta["ply_file_path"])
        if ply.is_file():
            import trimesh

            try:
                cloud = trimesh.load(ply, process=False)
            except Exception as exc:  # noqa: BLE001 - any reader failure is a bad file
                raise InputError(f"{ply}: not a readable point cloud ({type(exc).__name__})") from None
            verts = np.asarray(getattr(cloud, "vertices", np.zeros((0, 3))), dtype=np.float64)
            return verts.reshape(-1, 3), str(ply.relative_to(folder))
    model = find_model(folder)
    if model is None:
        return None
    f = model_files(model, "points3D")
    pts = read_points3d(f).xyz
    tf = colmap_to_dataset(meta, where)
    if tf is not None:
        pts = pts @ tf[0].T + tf[1]
    return pts, str(f.relative_to(folder))


def estimate_box(c2w: Tensor | np.ndarray, intrinsics: Sequence[Intrinsics],
                 points: tuple[np.ndarray, str] | None = None, where: str = "the capture") -> SceneBox:
    """A box from the cameras (:func:`box_from_cameras`), tightened to the SfM points when they give one
    (:func:`box_from_points`, inside the camera cube grown 1.5x); the source says which."""
    n = len(c2w)
    cam = box_from_cameras(c2w, intrinsics, where)
    if points is not None:
        got = box_from_points(points[0], c2w, intrinsics, near=cam)
        if got is not None:
            return SceneBox(got[0], f"estimated from {got[1]} SfM points ({points[1]}) that >= 1/4 of the {n} "
                                    "cameras see")
    return SceneBox(cam, f"estimated from {n} cameras (the point their optical axes pass nearest to, the views' "
                         "width there)")


def cameras_seeing_box(aabb: Tensor, c2w: Tensor | np.ndarray, intrinsics: Sequence[Intrinsics]) -> np.ndarray:
    """(N,) bool: whether each camera sees some of the box: it is inside it, a corner or the centre of the
    box projects into its image in front of it, or one of a 5 x 5 grid of its pixel rays hits the box."""
    from codesign.geometry.rays import ray_aabb

    box = np.asarray(aabb, dtype=np.float64)
    c2w = np.asarray(c2w, dtype=np.float64)
    corners = np.array([[box[i][0], box[j][1], box[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    probe = np.concatenate([corners, box.mean(0, keepdims=True)])
    seen = np.zeros(len(c2w), dtype=bool)
    for n, (T, K) in enumerate(zip(c2w, intrinsics)):
        centre = T[:3, 3]
        if ((centre >= box[0]) & (centre <= box[1])).all():
            seen[n] = True
            continue
        uv, z = _project(probe, T, K)
        if ((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= K.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= K.height)).any():
            seen[n] = True
            continue
        u, v = np.meshgrid(np.linspace(0, K.width, 5), np.linspace(0, K.height, 5))
        d = np.stack([(u - K.cx) / K.fx, -(v - K.cy) / K.fy, -np.ones_like(u)], axis=-1).reshape(-1, 3) @ T[:3, :3].T
        o = np.broadcast_to(centre, d.shape)
        _, _, hit = ray_aabb(torch.from_numpy(o.copy()), torch.from_numpy(d), torch.from_numpy(box))
        seen[n] = bool(hit.any())
    return seen


def check_cameras_see_box(box: SceneBox, c2w: Tensor | np.ndarray, intrinsics: Sequence[Intrinsics],
                          where: str) -> int:
    """The number of cameras that see ``box``; none is an :class:`InputError` saying what to fix."""
    seen = cameras_seeing_box(box.aabb, c2w, intrinsics)
    if not seen.any():
        raise InputError(
            f"{where}: none of the {len(seen)} cameras looks at the scene box {format_box(box.aabb)} ({box.source}); "
            "the poses are probably in OpenCV axes (camera looks down +z: flip the y and z columns of "
            "transform_matrix) or world-to-camera (invert them), or the box is in other units than the poses")
    return int(seen.sum())


def _llff_beside(folder: Path, c2w: np.ndarray, intrinsics: Sequence[Intrinsics], names: Sequence[str]) -> SceneBox | None:
    """The near/far box of a ``poses_bounds.npy`` beside a transforms.json (``photos2dataset`` writes both),
    when its poses are the json's (rows in sorted file-name order, centres within 1e-4 of the scene's size)."""
    pb = folder / "poses_bounds.npy"
    if not pb.is_file() or not names:
        return None
    from codesign.data.llff import llff_to_c2w

    try:
        arr = np.load(pb, allow_pickle=False).astype(np.float64)
    except (ValueError, OSError):
        return None
    if arr.ndim != 2 or arr.shape != (len(c2w), 17) or not np.isfinite(arr).all():
        return None
    order = sorted(range(len(names)), key=lambda i: Path(names[i]).name)
    poses = llff_to_c2w(arr[:, :15].reshape(-1, 3, 5))
    ours = c2w[order]
    scale = max(float(np.ptp(ours[:, :3, 3], axis=0).max()), 1e-9)
    if np.abs(poses[:, :3, 3] - ours[:, :3, 3]).max() > 1e-4 * scale:
        return None
    nf = arr[:, 15:17]
    if (nf <= 0).any() or (nf[:, 0] > nf[:, 1]).any():
        return None
    box = box_from_near_far(ours, [intrinsics[i] for i in order], nf)
    return SceneBox(box, "from poses_bounds.npy near/far (each camera's frustum between its bounds; none in the json)")


def resolve_scene_box(ds: Any, source: Path, where: str | None = None) -> SceneBox:
    """The box ``codesign train`` uses for a loaded dataset (:class:`~codesign.data.types.ViewDataset`).

    A forward-facing LLFF capture (``ds.ndc``) lives in the NDC cube ``[-1, 1]^3``. Otherwise: the box the
    loader read from the file (``ds.aabb``, ``ds.aabb_source``), else a ``poses_bounds.npy`` beside the json
    with the same poses (:func:`box_from_near_far`), else :func:`estimate_box` from the cameras and the SfM
    points beside it (:func:`read_sfm_points`). Then :func:`check_cameras_see_box`.
    """
    source = Path(source)
    json_path = source if source.suffix == ".json" else source / "transforms.json"
    where = where or str(json_path if json_path.is_file() else source)
    if getattr(ds, "ndc", False):
        nf = ds.near_far
        extra = f": near/far {float(nf[:, 0].min()):.3g}..{float(nf[:, 1].max()):.3g} after NeRF's rescale" if nf is not None else ""
        return SceneBox(torch.tensor(NDC_BOX), f"(the NDC cube of a forward-facing LLFF capture, poses_bounds.npy{extra})")
    c2w = ds.c2w.detach().cpu().double().numpy()
    if ds.aabb is not None:
        box = SceneBox(torch.as_tensor(ds.aabb, dtype=torch.float32), getattr(ds, "aabb_source", "") or "from the dataset")
    else:
        folder = json_path.parent
        meta: dict = {}
        if json_path.is_file():
            try:
                meta = json.loads(json_path.read_text(encoding="utf-8"))
            except (json.JSONDecodeError, UnicodeDecodeError):
                meta = {}
        box = _llff_beside(folder, c2w, ds.intrinsics, ds.names)
        if box is None:
            est = estimate_box(c2w, ds.intrinsics, read_sfm_points(folder, meta, where), where)
            box = SceneBox(est.aabb, f"{est.source} (no box in {json_path.name})")
    check_cameras_see_box(box, c2w, ds.intrinsics, where)
    return box
