"""A COLMAP sparse model beside a capture: its 3D points and where each image saw them.

``photos2dataset`` (:mod:`codesign.data.sfm`) writes the model it posed the photos with to ``sparse/``
(binary); COLMAP and nerfstudio's ``ns-process-data`` leave one in ``sparse/0`` (binary or text). Two
things are read from it, both by hand in COLMAP's documented layouts, so no COLMAP install is needed to
train on a capture:

* :func:`read_points3d`: the points (id, xyz, mean reprojection error in pixels), for the scene box
  (:mod:`codesign.data.bounds`);
* :func:`read_observations`: for each image, the pixel positions of its keypoints that became 3D points and
  those points' ids, for depth supervision along those pixels' rays (:func:`keypoint_depths`, DS-NeRF).

Binary layouts (little-endian), from COLMAP's ``src/colmap/scene/reconstruction_io.cc`` documentation:
``points3D.bin``: u64 count, then per point u64 id, 3 f64 xyz, 3 u8 rgb, f64 error, u64 track length and
that many (i32 image id, i32 point2D index) pairs. ``images.bin``: u64 count, then per image i32 id, 4 f64
qvec, 3 f64 tvec, i32 camera id, the name (NUL-terminated), u64 point count and that many (f64 x, f64 y,
i64 point3D id; -1 when the keypoint has no 3D point). Pixel positions put the top-left image corner at
(0, 0), so pixel ``(u, v)`` spans ``[u, u + 1) x [v, v + 1)``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from codesign.errors import InputError

__all__ = ["SfmPoints", "find_model", "read_points3d", "read_observations", "model_files", "keypoint_depths"]

MODEL_FOLDERS = ("sparse", "sparse/0", "colmap/sparse/0")
"""Where a capture's COLMAP model is looked for, beside its transforms.json (photos2dataset; COLMAP;
nerfstudio's ns-process-data)."""


@dataclass(frozen=True)
class SfmPoints:
    """A sparse model's 3D points: ids (M,) int64, xyz (M, 3) float64 in COLMAP's frame, mean reprojection
    error (M,) in pixels."""

    ids: np.ndarray
    xyz: np.ndarray
    error: np.ndarray


def model_files(folder: Path, stem: str) -> Path | None:
    """``folder``'s ``{stem}.bin`` or ``{stem}.txt``, whichever exists (binary first), else None."""
    for ext in (".bin", ".txt"):
        f = folder / f"{stem}{ext}"
        if f.is_file():
            return f
    return None


def find_model(capture: Path) -> Path | None:
    """The first folder of :data:`MODEL_FOLDERS` under ``capture`` that holds a points3D file, else None."""
    for sub in MODEL_FOLDERS:
        if model_files(capture / sub, "points3D") is not None:
            return capture / sub
    return None


def read_points3d(path: Path) -> SfmPoints:
    """COLMAP ``points3D.bin`` or ``points3D.txt`` (``POINT3D_ID X Y Z R G B ERROR TRACK[]`` per line)."""
    if path.suffix == ".txt":
        rows = []
        for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
            parts = line.split()
            if not parts or parts[0].startswith("#"):
                continue
            try:
                rows.append([float(parts[0]), *(float(v) for v in parts[1:4]), float(parts[7])])
            except (ValueError, IndexError):
                raise InputError(f"{path}: line {line[:40]!r} is not 'POINT3D_ID X Y Z R G B ERROR ...'") from None
        a = np.asarray(rows, dtype=np.float64).reshape(-1, 5)
        return SfmPoints(a[:, 0].astype(np.int64), a[:, 1:4], a[:, 4])
    data = path.read_bytes()
    try:
        (n,) = struct.unpack_from("<Q", data, 0)
        ids, xyz, err = np.empty(n, np.int64), np.empty((n, 3)), np.empty(n)
        off = 8
        for k in range(n):
            ids[k] = struct.unpack_from("<Q", data, off)[0]
            xyz[k] = struct.unpack_from("<3d", data, off + 8)
            err[k], track = struct.unpack_from("<dQ", data, off + 35)
            off += 51 + 8 * track
    except struct.error:
        raise InputError(f"{path}: not a COLMAP points3D.bin file (truncated)") from None
    return SfmPoints(ids, xyz, err)


def read_observations(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """COLMAP ``images.bin`` / ``images.txt``: per image name, its keypoints that have a 3D point: pixel
    positions (K, 2) float64 (x right, y down, the image's top-left corner at 0) and the points' ids (K,)."""
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if path.suffix == ".txt":
        lines = [ln for ln in path.read_text(encoding="utf-8", errors="replace").splitlines()
                 if ln.strip() and not ln.lstrip().startswith("#")]
        if len(lines) % 2:
            raise InputError(f"{path}: expected two lines per image (its pose, then its keypoints)")
        for head, pts in zip(lines[0::2], lines[1::2]):
            parts = head.split()
            if len(parts) < 10:
                raise InputError(f"{path}: line {head[:40]!r} is not 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'")
            try:
                a = np.asarray(pts.split(), dtype=np.float64).reshape(-1, 3)
            except ValueError:
                raise InputError(f"{path}: the keypoints of {parts[9]} are not 'X Y POINT3D_ID' triples") from None
            keep = a[:, 2] >= 0
            out[" ".join(parts[9:])] = (a[keep, :2], a[keep, 2].astype(np.int64))
        return out
    data = path.read_bytes()
    rec = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
    try:
        (n,) = struct.unpack_from("<Q", data, 0)
        off = 8
        for _ in range(n):
            end = data.index(b"\0", off + 64)
            name = data[off + 64:end].decode("utf-8", errors="replace")
            (m,) = struct.unpack_from("<Q", data, end + 1)
            a = np.frombuffer(data, dtype=rec, count=m, offset=end + 9)
            keep = a["id"] >= 0
            out[name] = (np.stack([a["x"][keep], a["y"][keep]], axis=1), a["id"][keep].astype(np.int64))
            off = end + 9 + 24 * m
    except (struct.error, ValueError):
        raise InputError(f"{path}: not a COLMAP images.bin file (truncated)") from None
    return out


def keypoint_depths(
    capture: Path,
    meta: dict,
    names: list[str],
    c2w: np.ndarray,
    widths: tuple[int, int],
    heights: tuple[int, int],
    *,
    max_error: float = 2.0,
    where: str = "",
) -> tuple[np.ndarray, str] | None:
    """Depth along the ray of every pixel where a view saw a structure-from-motion point (DS-NeRF's sparse
    depth): (K, 4) float32 rows ``[view, u, v, t]``, ``t`` the distance from the camera centre to the point in
    the dataset's frame (rays have unit directions, so it is the ray's ``t`` at the point), with where the model
    came from; None when the capture has no model with images.

    ``names``: the views' file paths (matched to the model's image names by file name); ``c2w`` (N, 4, 4) their
    poses in the dataset's frame (``sfm_normalisation`` / ``applied_transform`` map the model there,
    :func:`codesign.data.bounds.colmap_to_dataset`); ``widths`` / ``heights``: (the size keypoints were measured
    at, the views' size) to scale pixel positions by (a downscaled dataset). Points whose mean reprojection
    error exceeds ``max_error`` px, and keypoints behind their camera, are dropped.
    """
    from codesign.data.bounds import colmap_to_dataset

    model = find_model(capture)
    img_file = None if model is None else model_files(model, "images")
    if img_file is None:
        return None
    pts = read_points3d(model_files(model, "points3D"))
    obs = read_observations(img_file)
    by_file = {Path(k).name: v for k, v in obs.items()}
    xyz = pts.xyz
    tf = colmap_to_dataset(meta, where or str(capture))
    if tf is not None:
        xyz = xyz @ tf[0].T + tf[1]
    order = np.argsort(pts.ids)
    sorted_ids = pts.ids[order]
    sx, sy = widths[1] / widths[0], heights[1] / heights[0]
    rows = []
    for view, name in enumerate(names):
        got = by_file.get(Path(name).name)
        if got is None:
            continue
        xy, pid = got
        pos = np.searchsorted(sorted_ids, pid).clip(0, len(sorted_ids) - 1)
        found = sorted_ids[pos] == pid
        k = order[pos[found]]
        keep = pts.error[k] <= max_error
        k, xy = k[keep], xy[found][keep]
        T = np.asarray(c2w[view], dtype=np.float64)
        rel = xyz[k] - T[:3, 3]
        ahead = (rel @ -T[:3, 2]) > 0  # in front of the camera (OpenGL: it looks down -z)
        u = np.floor(xy[ahead, 0] * sx).clip(0, widths[1] - 1)
        v = np.floor(xy[ahead, 1] * sy).clip(0, heights[1] - 1)
        t = np.linalg.norm(rel[ahead], axis=1)
        rows.append(np.stack([np.full_like(t, view), u, v, t], axis=1))
    out = np.concatenate(rows).astype(np.float32) if rows else np.zeros((0, 4), np.float32)
    return (out, str(img_file.relative_to(capture))) if len(out) else None
