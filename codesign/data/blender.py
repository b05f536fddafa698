"""Blender / nerfstudio ``transforms.json`` datasets: load them into a :class:`ViewDataset` and write them back.

The format (as written by Blender's NeRF exporter, instant-ngp and nerfstudio's ``ns-process-data``):

* intrinsics, globally or per frame (a frame's keys override the global ones): ``fl_x``, ``fl_y``, ``cx``,
  ``cy``, ``w``, ``h`` in pixels, or ``camera_angle_x`` (and optionally ``camera_angle_y``) in radians with
  ``w``/``h`` taken from the image; missing ``cx``/``cy`` mean the image centre. OpenCV lens distortion
  ``k1, k2, k3, p1, p2`` is kept in :attr:`Intrinsics.distortion` (``camera_model`` ``OPENCV`` or a pinhole
  one; fisheye models and ``k4`` are rejected);
* ``frames``: ``file_path`` (relative to the json's folder, with or without extension), ``transform_matrix``
  (4x4 camera-to-world, OpenGL axes: exactly our convention), optional ``mask_path`` (single-channel image,
  0 = background) and ``depth_file_path``;
* optional ``aabb`` ([[min], [max]]) and ``background`` (RGB in [0, 1]) keys; the scene's box also comes from
  ``scene_box`` or instant-ngp's ``aabb_scale`` / ``scale`` / ``offset`` or nerfstudio's ``transform`` /
  ``scale`` (:func:`codesign.data.bounds.box_from_transforms`; ``ViewDataset.aabb_source`` says which).

Depth units: depth files hold z-depth. ``.npy`` files are read as metres and 16-bit PNGs as **millimetres**
(nerfstudio's convention), unless the json gives ``depth_unit_scale_factor`` (global or per frame), which
then converts the stored values of every depth file to metres (``metres = value * factor``). 0 means no depth.

RGBA images: alpha becomes the mask (unless a ``mask_path`` is given) and the colour is composited onto the
background colour (sRGB values, as NeRF does for the Blender scenes).

Example:
    >>> import tempfile
    >>> ds = ViewDataset(images=torch.zeros(1, 4, 6, 3), c2w=torch.eye(4)[None],
    ...                  intrinsics=[Intrinsics(fx=5.0, fy=5.0, cx=3.0, cy=2.0, width=6, height=4)])
    >>> path = write_transforms(ds, tempfile.mkdtemp())
    >>> load_transforms(path).images.shape
    torch.Size([1, 4, 6, 3])
"""

from __future__ import annotations

import io
import json
import math
import os
import re
from pathlib import Path
from typing import Any, Literal, assert_never

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from codesign.io import atomic_write_bytes, encode_png
from codesign.data.bounds import box_from_transforms
from codesign.data.colmap_model import keypoint_depths
from codesign.data.types import ViewDataset
from codesign.geometry.camera import Intrinsics
from codesign.errors import InputError, MissingInputError

__all__ = ["load_transforms", "write_transforms", "read_image", "resize_area"]

_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG", ".webp", ".tif", ".tiff", ".bmp")
_PINHOLE_MODELS = {"OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"}
# A rigid pose's rotation block satisfies R^T R = I; json files store ~7 significant digits, so allow this.
_RIGID_TOL = 1e-4
# Background of RGBA images when neither the json nor the caller gives one: white, as NeRF uses for Blender scenes.
_DEFAULT_BACKGROUND = (1.0, 1.0, 1.0)


# ----------------------------------------------------------------------------------------------------------------
# Image helpers shared by the loaders of this package (llff.py uses them too).


def read_image(path: Path) -> np.ndarray:
    """Image file -> float32 (H, W, C) in [0, 1], C in {1, 3, 4}; 8-bit files give exactly ``byte / 255``."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise MissingInputError(f"image file {path} does not exist")
    try:
        with Image.open(path) as img:
            if img.mode == "P":
                img = img.convert("RGBA" if "transparency" in img.info else "RGB")
            elif img.mode in ("LA", "PA"):
                img = img.convert("RGBA")
            elif img.mode == "CMYK":
                img = img.convert("RGB")
            arr = np.asarray(img)
    except (UnidentifiedImageError, OSError) as e:
        raise InputError(f"image file {path} cannot be read as an image ({e})") from None
    if arr.dtype == np.bool_:
        arr = arr.astype(np.float32)
    elif arr.dtype == np.uint8:
        arr = arr.astype(np.float32) / np.float32(255.0)
    elif arr.dtype in (np.uint16, np.dtype(">u2"), np.int32):
        arr = arr.astype(np.float32) / np.float32(65535.0)
    elif arr.dtype.kind == "f":
        arr = arr.astype(np.float32)
    else:
        raise InputError(f"image file {path} has unsupported pixel type {arr.dtype}")
    if arr.ndim == 2:
        arr = arr[..., None]
    return arr


def resize_area(x: Tensor, height: int, width: int) -> Tensor:
    """Box-filter resize of (N, H, W, C) images (exact block means when the factor is an integer)."""
    if x.shape[1] == height and x.shape[2] == width:
        return x
    y = F.interpolate(x.permute(0, 3, 1, 2), size=(height, width), mode="area")
    return y.permute(0, 2, 3, 1).contiguous()


def _resize_depth(depth: Tensor, height: int, width: int) -> Tensor:
    """Resize (N, H, W) z-depth, averaging only valid (non-zero) depths so object edges do not blend with 0."""
    valid = (depth > 0).to(depth.dtype)
    num = resize_area((depth * valid)[..., None], height, width)[..., 0]
    den = resize_area(valid[..., None], height, width)[..., 0]
    # den > 0 exactly where some valid depth fell in the cell; elsewhere the result is 0 (no depth).
    return torch.where(den > 0, num / den.clamp_min(torch.finfo(depth.dtype).tiny), torch.zeros_like(num))


# ----------------------------------------------------------------------------------------------------------------
# Loading


def _resolve_json(path: Path, split: str | None) -> tuple[Path, bool]:
    """The json file to read, and whether it is already the split's own file (``transforms_{split}.json``)."""
    if path.is_dir():
        if split is not None and (path / f"transforms_{split}.json").is_file():
            return path / f"transforms_{split}.json", True
        candidate = path / "transforms.json"
        if not candidate.is_file():
            want = f"transforms_{split}.json or transforms.json" if split else "transforms.json"
            raise MissingInputError(f"no {want} in folder {path}")
        return candidate, False
    if not path.is_file():
        raise MissingInputError(f"transforms file {path} does not exist")
    return path, split is not None and path.name == f"transforms_{split}.json"


def _number(meta: dict, key: str, where: str) -> float | None:
    if key not in meta or meta[key] is None:
        return None
    v = meta[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"{where}: '{key}' must be a finite number, got {v!r}")
    return float(v)


def _intrinsics(cam: dict, img_w: int, img_h: int, where: str) -> Intrinsics:
    """Intrinsics from merged global + frame keys; (img_w, img_h) is the full-resolution image size."""
    model = cam.get("camera_model")
    if model is not None and model not in _PINHOLE_MODELS:
        raise InputError(
            f"{where}: camera_model {model!r} is not supported (only OpenCV/pinhole distortion: {sorted(_PINHOLE_MODELS)}); "
            "undistort the images first"
        )
    if cam.get("is_fisheye"):
        raise InputError(f"{where}: 'is_fisheye' cameras (instant-ngp) are not supported; undistort the images first")
    k4 = _number(cam, "k4", where)
    if k4:
        raise InputError(f"{where}: k4 = {k4} (fisheye / 8-parameter model) is not supported; undistort the images first")
    w, h = _number(cam, "w", where), _number(cam, "h", where)
    w, h = (img_w if w is None else w), (img_h if h is None else h)
    if int(w) != img_w or int(h) != img_h:
        raise InputError(f"{where}: image is {img_w}x{img_h} but the transforms give w = {w:g}, h = {h:g}")
    fx, fy = _number(cam, "fl_x", where), _number(cam, "fl_y", where)
    ax, ay = _number(cam, "camera_angle_x", where), _number(cam, "camera_angle_y", where)
    for key, a in (("camera_angle_x", ax), ("camera_angle_y", ay)):
        if a is not None and not 0.0 < a < math.pi:
            raise InputError(f"{where}: '{key}' must be a field of view in radians in (0, pi), got {a}")
    if fx is None and ax is not None:
        fx = 0.5 * img_w / math.tan(0.5 * ax)
    if fy is None and ay is not None:
        fy = 0.5 * img_h / math.tan(0.5 * ay)
    if fx is None and fy is None:
        raise InputError(f"{where}: no intrinsics; give fl_x (and fl_y, cx, cy) or camera_angle_x, globally or per frame")
    fx = fy if fx is None else fx
    fy = fx if fy is None else fy
    if not (fx > 0 and fy > 0):
        raise InputError(f"{where}: focal lengths must be > 0, got fl_x={fx}, fl_y={fy}")
    cx, cy = _number(cam, "cx", where), _number(cam, "cy", where)
    dist = tuple(_number(cam, k, where) or 0.0 for k in ("k1", "k2", "k3", "p1", "p2"))
    return Intrinsics(
        fx=fx, fy=fy, cx=img_w / 2.0 if cx is None else cx, cy=img_h / 2.0 if cy is None else cy,
        width=img_w, height=img_h, distortion=dist,  # type: ignore[arg-type]
    )


def _pose(frame: dict, where: str) -> np.ndarray:
    if "transform_matrix" not in frame:
        raise InputError(f"{where}: missing 'transform_matrix' (4x4 camera-to-world pose)")
    try:
        T = np.asarray(frame["transform_matrix"], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: 'transform_matrix' is not a numeric 4x4 matrix") from None
    if T.shape != (4, 4):
        raise InputError(f"{where}: 'transform_matrix' must be 4x4, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise InputError(f"{where}: 'transform_matrix' contains NaN or inf")
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
        raise InputError(f"{where}: 'transform_matrix' last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    ortho = float(np.abs(R.T @ R - np.eye(3)).max())
    if ortho > _RIGID_TOL or np.linalg.det(R) <= 0:
        raise InputError(
            f"{where}: 'transform_matrix' is not a rigid pose (|R^T R - I| = {ortho:.3g}, det R = {np.linalg.det(R):.3g}); "
            "expected a rotation and a translation, without scale, shear or reflection"
        )
    return T


def _find_file(base: Path, rel: str, where: str, what: str) -> Path:
    p = base / rel
    if p.is_file():
        return p
    if p.suffix.lower() not in _IMAGE_EXTS:
        for ext in _IMAGE_EXTS:
            q = p.with_name(p.name + ext)
            if q.is_file():
                return q
    raise MissingInputError(f"{where}: {what} {p} does not exist")


def _read_depth(path: Path, scale: float | None, where: str) -> np.ndarray:
    if not path.is_file():
        raise MissingInputError(f"{where}: depth file {path} does not exist")
    if path.suffix.lower() == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise InputError(f"{where}: depth file {path} is not a readable .npy array ({e})") from None
        d = d.astype(np.float64) * (1.0 if scale is None else scale)
    else:
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(path) as img:
                d = np.asarray(img)
        except (UnidentifiedImageError, OSError) as e:
            raise InputError(f"{where}: depth file {path} cannot be read ({e})") from None
        if d.dtype.kind not in "ui":
            raise InputError(f"{where}: depth image {path} must hold integers (16-bit millimetres), got {d.dtype}")
        d = d.astype(np.float64) * (1e-3 if scale is None else scale)
    if d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise InputError(f"{where}: depth {path} must be (H, W), got shape {d.shape}")
    if not np.isfinite(d).all() or (d < 0).any():
        raise InputError(f"{where}: depth {path} has negative or non-finite values")
    return d.astype(np.float32)


def _split_filter(meta: dict, frames: list, split: str, json_path: Path) -> list:
    key = f"{split}_filenames"
    if key not in meta:
        raise InputError(
            f"{json_path}: split {split!r} requested but there is no transforms_{split}.json beside it and no "
            f"'{key}' list in it; pass split=None to load every frame"
        )
    base = json_path.parent
    wanted = {os.path.normpath(base / f) for f in meta[key]}
    picked = [fr for fr in frames if isinstance(fr, dict) and os.path.normpath(base / str(fr.get("file_path", ""))) in wanted]
    if not picked:
        raise InputError(f"{json_path}: no frame's file_path matches the '{key}' list")
    return picked


def _downscaled_path(img_path: Path, downscale: int) -> Path | None:
    """nerfstudio's pre-downscaled copy ``images_{d}/name`` of ``images/name``, when it exists."""
    if downscale == 1:
        return None
    cand = img_path.parent.with_name(f"{img_path.parent.name}_{downscale}") / img_path.name
    return cand if cand.is_file() else None


def load_transforms(
    path: str | os.PathLike,
    split: str | None = None,
    downscale: int = 1,
    *,
    background: tuple[float, float, float] | None = None,
) -> ViewDataset:
    """Load a Blender / nerfstudio ``transforms.json`` dataset.

    Args:
        path: the json file, or its folder (then ``transforms_{split}.json`` when it exists, else
            ``transforms.json``).
        split: None for every frame; otherwise the split's own json (Blender's ``transforms_train.json``...) or
            the frames listed in the json's ``{split}_filenames`` (nerfstudio).
        downscale: integer factor by which images, masks, depths and intrinsics are reduced (box filter; depth
            averages valid pixels only). nerfstudio's pre-downscaled ``images_{d}/`` copies are used when present
            and the json gives ``w``/``h``.
        background: colour RGBA images are composited onto; default: the json's ``background``, else white.

    Returns:
        :class:`ViewDataset` with images (N, H, W, 3) float32 (8-bit files: exactly ``byte / 255`` at
        ``downscale=1``), c2w (N, 4, 4) float32 OpenGL, masks from ``mask_path`` or alpha (else None), depths in
        metres (else None), names = the frames' ``file_path`` strings, aabb from the json's first bound
        (:func:`codesign.data.bounds.box_from_transforms`; else None) with ``aabb_source`` naming the key.

    Raises:
        FileNotFoundError: the json, an image, mask or depth file is missing.
        ValueError: invalid JSON, missing keys, bad intrinsics, non-rigid / non-finite / wrongly shaped poses,
            images of different sizes; the message names the file and frame.
    """
    if isinstance(downscale, bool) or not isinstance(downscale, int) or downscale < 1:
        raise ValueError(f"load_transforms: downscale must be an integer >= 1, got {downscale!r}")
    json_path, is_split_file = _resolve_json(Path(path), split)
    try:
        meta = json.loads(json_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise InputError(f"{json_path}: invalid JSON ({e})") from None
    except UnicodeDecodeError as e:
        raise InputError(f"{json_path}: not a UTF-8 text file ({e})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{json_path}: top level must be a JSON object with a 'frames' list")
    frames = meta.get("frames")
    if frames is None:
        raise InputError(f"{json_path}: missing key 'frames'")
    if not isinstance(frames, list) or not frames:
        raise InputError(f"{json_path}: 'frames' must be a non-empty list")
    if split is not None and not is_split_file:
        frames = _split_filter(meta, frames, split, json_path)
    base = json_path.parent
    global_cam = {k: v for k, v in meta.items() if k != "frames"}
    bg = background if background is not None else meta.get("background", _DEFAULT_BACKGROUND)
    try:
        bg = tuple(float(c) for c in bg)
    except (TypeError, ValueError):
        raise InputError(f"{json_path}: 'background' must be 3 numbers in [0, 1], got {bg!r}") from None
    if len(bg) != 3 or not all(0.0 <= c <= 1.0 for c in bg):
        raise InputError(f"{json_path}: 'background' must be 3 numbers in [0, 1], got {bg!r}")

    images, Ks, poses, names = [], [], [], []
    for i, frame in enumerate(frames):
        where = f"{json_path} frame {i}"
        if not isinstance(frame, dict):
            raise InputError(f"{where}: each frame must be a JSON object")
        if "file_path" not in frame:
            raise InputError(f"{where}: missing 'file_path'")
        rel = str(frame["file_path"])
        where = f"{json_path} frame {i} ({rel})"
        poses.append(_pose(frame, where))
        cam = {**global_cam, **frame}
        img_path = _find_file(base, rel, where, "image file")
        small = _downscaled_path(img_path, downscale)
        if small is not None and _number(cam, "w", where) is not None and _number(cam, "h", where) is not None:
            full_w, full_h = int(_number(cam, "w", where)), int(_number(cam, "h", where))  # type: ignore[arg-type]
            img = read_image(small)
            full = _intrinsics(cam, full_w, full_h, where)
            want_w, want_h = round(full_w / downscale), round(full_h / downscale)
            if abs(img.shape[1] - want_w) > 1 or abs(img.shape[0] - want_h) > 1:
                raise InputError(
                    f"{where}: downscaled image {small} is {img.shape[1]}x{img.shape[0]}, expected about {want_w}x{want_h}"
                )
            K = _scaled_to(full, img.shape[1], img.shape[0])
        else:
            img = read_image(img_path)
            full_h, full_w = img.shape[:2]
            K = _intrinsics(cam, full_w, full_h, where)
            if downscale > 1:
                K = K.scaled(1.0 / downscale)
        sizes = {img.shape[:2], (full_h, full_w)}
        rgb, alpha = _split_alpha(img)
        if alpha is not None:
            rgb = rgb * alpha + np.asarray(bg, dtype=np.float32) * (1.0 - alpha)
        mask = alpha[..., 0] if alpha is not None else None
        if frame.get("mask_path"):
            mp = _find_file(base, str(frame["mask_path"]), where, "mask file")
            m = read_image(mp)[..., 0]
            if m.shape not in sizes:
                raise InputError(f"{where}: mask {mp} is {m.shape[1]}x{m.shape[0]} but the image is {img.shape[1]}x{img.shape[0]}")
            mask = m
        depth = None
        if frame.get("depth_file_path"):
            scale = _number(cam, "depth_unit_scale_factor", where)
            depth = _read_depth(base / str(frame["depth_file_path"]), scale, where)
            if depth.shape not in sizes:
                raise InputError(
                    f"{where}: depth {frame['depth_file_path']} is {depth.shape[1]}x{depth.shape[0]} but the image is {full_w}x{full_h}"
                )
        images.append((rgb, mask, depth, img_path))
        Ks.append(K)
        names.append(rel)

    # Every view must share one size (ViewDataset stacks them).
    H, W = Ks[0].height, Ks[0].width
    for (_, _, _, p), K in zip(images, Ks):
        if (K.width, K.height) != (W, H):
            raise InputError(
                f"{json_path}: inconsistent image sizes: {p} is {K.width}x{K.height} but the first frame is {W}x{H}"
            )
    out_imgs, out_masks, out_depths = [], [], []
    has_mask = [m is not None for _, m, _, _ in images]
    has_depth = [d is not None for _, _, d, _ in images]
    if any(has_mask) and not all(has_mask):
        raise InputError(f"{json_path}: some frames have masks (mask_path or alpha) and others not; give all or none")
    if any(has_depth) and not all(has_depth):
        raise InputError(f"{json_path}: some frames have depth_file_path and others not; give all or none")
    for rgb, mask, depth, p in images:
        t = resize_area(torch.from_numpy(np.ascontiguousarray(rgb[..., :3]))[None], H, W)[0]
        out_imgs.append(t)
        if mask is not None:
            out_masks.append(resize_area(torch.from_numpy(np.ascontiguousarray(mask))[None, ..., None], H, W)[0, ..., 0])
        if depth is not None:
            out_depths.append(_resize_depth(torch.from_numpy(depth)[None], H, W)[0])

    box = box_from_transforms(meta, str(json_path), json_path.name)  # aabb, scene_box, aabb_scale, ... (bounds.py)
    c2w = np.stack(poses)
    # Keypoints were measured on the photos the model was made from: the json's w/h (else the files' own size).
    measured = (int(_number(global_cam, "w", str(json_path)) or full_w), int(_number(global_cam, "h", str(json_path)) or full_h))
    kp = keypoint_depths(base, meta, names, c2w, (measured[0], W), (measured[1], H), where=str(json_path))

    return ViewDataset(
        images=torch.stack(out_imgs).float().clamp(0.0, 1.0),
        intrinsics=Ks,
        c2w=torch.from_numpy(c2w).float(),
        masks=torch.stack(out_masks).float().clamp(0.0, 1.0) if out_masks else None,
        depths=torch.stack(out_depths).float() if out_depths else None,
        names=names,
        aabb=None if box is None else box.aabb,
        background=bg,  # type: ignore[arg-type]
        aabb_source="" if box is None else box.source,
        sfm_depth=None if kp is None else torch.from_numpy(kp[0]),
    )


def _scaled_to(K: Intrinsics, width: int, height: int) -> Intrinsics:
    """Intrinsics of ``K``'s camera for its image resized to exactly ``width x height``."""
    sx, sy = width / K.width, height / K.height
    return Intrinsics(
        fx=K.fx * sx, fy=K.fy * sy, cx=K.cx * sx, cy=K.cy * sy, width=width, height=height, distortion=K.distortion
    )


def _split_alpha(img: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(H, W, C) -> RGB (H, W, 3) and alpha (H, W, 1) or None; grey images are replicated to 3 channels."""
    c = img.shape[-1]
    if c == 1:
        return np.repeat(img, 3, axis=-1), None
    if c == 3:
        return img, None
    if c == 4:
        return img[..., :3], img[..., 3:]
    raise InputError(f"image with {c} channels is not supported (expected grey, RGB or RGBA)")


# ----------------------------------------------------------------------------------------------------------------
# Writing


def _stem(name: str, i: int, used: set[str]) -> str:
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(name).stem) if name else ""
    stem = stem.strip("._") or f"frame_{i:05d}"
    if stem in used:
        stem = f"{stem}_{i:05d}"
    used.add(stem)
    return stem


def _to_uint8(x: Tensor, what: str) -> np.ndarray:
    a = x.detach().to("cpu", torch.float32).numpy()
    if not np.isfinite(a).all():
        raise ValueError(f"write_transforms: {what} contains NaN or inf")
    return np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8)


def _cam_dict(K: Intrinsics) -> dict[str, Any]:
    k1, k2, k3, p1, p2 = (float(c) for c in K.distortion)
    return {
        "camera_model": "OPENCV",
        "fl_x": float(K.fx), "fl_y": float(K.fy), "cx": float(K.cx), "cy": float(K.cy),
        "w": int(K.width), "h": int(K.height),
        "k1": k1, "k2": k2, "k3": k3, "p1": p1, "p2": p2,
    }


def write_transforms(
    dataset: ViewDataset, folder: str | os.PathLike, *, image_format: Literal["png", "jpg"] = "png"
) -> Path:
    """Write a :class:`ViewDataset` as a nerfstudio-style ``transforms.json`` folder; returns the json's path.

    Layout: ``images/<name>.png`` (RGB), ``masks/<name>.png`` (8-bit), ``depths/<name>.npy`` (float32 metres,
    with ``depth_unit_scale_factor: 1.0``), and ``transforms.json`` with the intrinsics (global when all views
    share them, else per frame), poses, ``aabb`` and ``background``. Every file is written atomically, the json
    last, so a reader never sees a json that points at missing files.

    Images are written as 8-bit PNG, which is lossless for 8-bit data: an image that is already quantised to
    multiples of 1/255 loads back bit-identical; any other float image is rounded to the nearest 1/255 (masks
    likewise). ``image_format="jpg"`` (quality 95) is lossy. ``near_far`` and ``ndc`` are not part of the format
    and are not written.
    """
    from PIL import Image

    n = len(dataset)
    if dataset.images.ndim != 4 or dataset.images.shape[-1] != 3:
        raise ValueError(f"write_transforms: dataset.images must be (N, H, W, 3), got {tuple(dataset.images.shape)}")
    if len(dataset.intrinsics) != n or tuple(dataset.c2w.shape) != (n, 4, 4):
        raise ValueError(
            f"write_transforms: need one intrinsics and one (4, 4) pose per image ({n}), got "
            f"{len(dataset.intrinsics)} and {tuple(dataset.c2w.shape)}"
        )
    if image_format not in ("png", "jpg"):
        raise ValueError(f"write_transforms: image_format must be 'png' or 'jpg', got {image_format!r}")
    match image_format:
        case "png":
            ext = ".png"
        case "jpg":
            ext = ".jpg"
        case _:
            assert_never(image_format)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    H, W = dataset.images.shape[1:3]
    shared = all(K == dataset.intrinsics[0] for K in dataset.intrinsics)
    meta: dict[str, Any] = dict(_cam_dict(dataset.intrinsics[0])) if shared else {}
    if dataset.depths is not None:
        meta["depth_unit_scale_factor"] = 1.0
    meta["background"] = [float(c) for c in dataset.background]
    if dataset.aabb is not None:
        meta["aabb"] = dataset.aabb.detach().cpu().double().tolist()
    frames = []
    used: set[str] = set()
    for i in range(n):
        K = dataset.intrinsics[i]
        if (K.width, K.height) != (W, H):
            raise ValueError(f"write_transforms: intrinsics {i} are {K.width}x{K.height} but the images are {W}x{H}")
        stem = _stem(dataset.names[i] if i < len(dataset.names) else "", i, used)
        rel = f"images/{stem}{ext}"
        rgb8 = _to_uint8(dataset.images[i], f"image {i}")
        if image_format == "png":
            data = encode_png(rgb8)
        else:
            buf = io.BytesIO()
            Image.fromarray(rgb8).save(buf, format="JPEG", quality=95)
            data = buf.getvalue()
        atomic_write_bytes(folder / rel, data)
        T = dataset.c2w[i].detach().cpu().double()
        if not torch.isfinite(T).all():
            raise ValueError(f"write_transforms: pose {i} contains NaN or inf")
        frame: dict[str, Any] = {"file_path": rel, "transform_matrix": T.tolist()}
        if not shared:
            frame.update(_cam_dict(K))
        if dataset.masks is not None:
            mrel = f"masks/{stem}.png"
            atomic_write_bytes(folder / mrel, encode_png(_to_uint8(dataset.masks[i], f"mask {i}")))
            frame["mask_path"] = mrel
        if dataset.depths is not None:
            drel = f"depths/{stem}.npy"
            d = dataset.depths[i].detach().cpu().float().numpy()
            if not np.isfinite(d).all():
                raise ValueError(f"write_transforms: depth {i} contains NaN or inf")
            dbuf = io.BytesIO()
            np.save(dbuf, d, allow_pickle=False)
            atomic_write_bytes(folder / drel, dbuf.getvalue())
            frame["depth_file_path"] = drel
        frames.append(frame)
    meta["frames"] = frames
    out = folder / "transforms.json"
    atomic_write_bytes(out, (json.dumps(meta, indent=2, allow_nan=False) + "\n").encode("utf-8"))
    return out
