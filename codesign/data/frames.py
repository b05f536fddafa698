"""Scene frames: the object posed in front of background photos, and their on-disk format (``frames.json``).

Synthetic frames (:func:`make_frames`) place the mesh upright-ish in front of the camera: the object's +z axis
(the can's axis, as in the YCB models) points up the image, turned by a random yaw about that axis, tilted
towards the camera by up to ``max_tilt_deg`` (the camera looks down on it, as on a table) with a small roll, at a
random distance, and shifted to a random place in the image that keeps the whole object (its bounding box's
8 corners) inside the frame.  The object is rendered with :mod:`codesign.data.synth` and composited over the
photo by its mask.  Held-out frames use other backgrounds *and* other poses: their sampler has its own seed
stream, derived from the scene seed.

Real frames (YCB-Video style: photos with known intrinsics and object pose) are brought as a folder::

    frames.json
    {"version": 1,
     "frames": [{"name": "kitchen_00", "split": "train" | "heldout",
                 "K": {"fx": .., "fy": .., "cx": .., "cy": .., "width": W, "height": H,
                       "distortion": [k1, k2, k3, p1, p2]},          # optional
                 "obj2cam": [[4 x 4]],        # object-to-camera, OpenGL camera axes (x right, y up, -z forward)
                 "background": "backgrounds/kitchen_00.png",  # photo without the object (optional if image given)
                 "mask": "masks/kitchen_00.png",              # 8-bit, 0 = background (H x W)
                 "image": "images/kitchen_00.png"}]}          # photo with the object (optional)

Paths are relative to the folder.  A pose from OpenCV-convention data (y down, +z forward) becomes ours as
``diag(1, -1, -1, 1) @ T_cv``.  When only the photo with the object is given it also serves as the background
(the rendered object is then composited over its own real appearance).

Example:
    >>> from codesign.data.procedural import make_can
    >>> fs = make_frames(make_can(), train_backgrounds=["skimage:coffee"], heldout_backgrounds=["skimage:rocket"],
    ...                  per_background=1, cameras=FrameCameras(resolution=(32, 32)))  # doctest: +SKIP
    >>> len(fs.train), len(fs.heldout)  # doctest: +SKIP
    (1, 1)
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh
from PIL import Image, UnidentifiedImageError
from torch import Tensor

from codesign.io import atomic_write_bytes, encode_png
from codesign.data.backgrounds import load_background
from codesign.data.synth import MeshRenderer
from codesign.data.types import Frame, FrameSet
from codesign.geometry.camera import Intrinsics, project_points
from codesign.errors import InputError, MissingInputError

__all__ = ["FrameCameras", "make_frames", "sample_object_pose", "save_frames", "load_frames"]

_MARGIN_PX = 2.0  # the object's projected box keeps this far from the image border
_SPLIT_STREAM = {"train": 0, "heldout": 1}


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    match axis:
        case "x":
            return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)
        case "y":
            return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)
        case _:
            return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


# Object axes -> camera axes for an upright object: object x -> camera x, object z (up) -> camera y (up),
# object y -> camera -z (away from the camera).
_UPRIGHT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def sample_object_pose(
    K: Intrinsics,
    bounds: np.ndarray,
    rng: np.random.Generator,
    *,
    distance: tuple[float, float] = (0.35, 0.6),
    max_tilt_deg: float = 30.0,
    max_tries: int = 200,
    yaw_deg: tuple[float, float] = (0.0, 360.0),
) -> Tensor:
    """A random upright-ish object-to-camera pose (4, 4) float64 that keeps the object box inside the image.

    Args:
        K: the frame's intrinsics.
        bounds: (2, 3) object box [min, max] in the object frame; its centre is what gets placed.
        rng: numpy generator (the only randomness).
        distance: range of the camera-to-box-centre depth in metres.
        max_tilt_deg: largest downward tilt of the view (0 = side view, 90 = top view).
        yaw_deg: range of the turn about the object's up axis (which side faces the camera; default any).

    Raises:
        ValueError: no pose keeps the object inside the image (the camera is too close for this fov).
    """
    lo, hi = np.asarray(bounds, dtype=np.float64)
    centre = 0.5 * (lo + hi)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    d0, d1 = float(distance[0]), float(distance[1])
    if not (0 < d0 <= d1):
        raise ValueError(f"frames distance range {distance} must satisfy 0 < near <= far (metres)")
    roll_max = math.radians(min(10.0, max_tilt_deg / 3.0))
    for attempt in range(max_tries):
        yaw = rng.uniform(math.radians(yaw_deg[0]), math.radians(yaw_deg[1]))
        tilt = math.radians(rng.uniform(0.0, max_tilt_deg))
        roll = rng.uniform(-roll_max, roll_max)
        R = _rot("z", roll) @ _rot("x", tilt) @ _UPRIGHT @ _rot("z", yaw)
        depth = rng.uniform(d0, d1)
        # Later tries shrink the offset range towards the image centre, so a tight fit still succeeds.
        shrink = 1.0 - attempt / max_tries
        u = K.cx + shrink * rng.uniform(-0.5, 0.5) * K.width
        v = K.cy + shrink * rng.uniform(-0.5, 0.5) * K.height
        # Camera-space point at that pixel and depth (OpenGL: y up, looking down -z); put the box centre there.
        target = np.array([(u - K.cx) / K.fx * depth, -(v - K.cy) / K.fy * depth, -depth])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = target - R @ centre
        T_t = torch.from_numpy(T)
        uv, z = project_points(K, T_t, torch.from_numpy(corners), apply_distortion=False)
        uv = uv.numpy()
        if np.all(z.numpy() > 0) and np.all(uv >= _MARGIN_PX) and np.all(uv[:, 0] <= K.width - _MARGIN_PX) and np.all(uv[:, 1] <= K.height - _MARGIN_PX):
            return T_t
    raise ValueError(
        f"no object pose fits a {K.width}x{K.height} image at distance {distance} m; increase the distance or the fov"
    )


def _stem(spec: str) -> str:
    base = spec.split(":", 1)[1] if spec.startswith("skimage:") else Path(spec).stem
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", base) or "bg"


def _composite(rgb: Tensor, mask: Tensor, background: Tensor) -> Tensor:
    m = mask[..., None]
    return rgb * m + background * (1.0 - m)


@dataclass(frozen=True)
class FrameCameras:
    """The camera of :func:`make_frames`' frames and where it sees the object from (:func:`sample_object_pose`)."""

    resolution: tuple[int, int] | list[int] = (128, 128)
    """(width, height) in pixels."""
    fov_deg: float = 50.0
    """Horizontal field of view."""
    distance: tuple[float, float] | list[float] = (0.35, 0.6)
    """(near, far) range of the object's depth in metres."""
    max_tilt_deg: float = 30.0
    """Largest downward view tilt."""
    yaw_deg: tuple[float, float] | list[float] = (0.0, 360.0)
    """Range of the object's turn about its up axis (which side faces the camera)."""


def make_frames(
    mesh: trimesh.Trimesh,
    *,
    train_backgrounds: list[str],
    heldout_backgrounds: list[str],
    per_background: int = 4,
    cameras: FrameCameras = FrameCameras(),
    seed: int = 0,
    base_dir: str | Path | None = None,
) -> FrameSet:
    """Synthetic scene frames: ``per_background`` posed, composited views of the mesh on each background (the
    object rendered flat: its unlit texture colour).

    Args:
        mesh: UV-textured mesh (object frame = mesh frame).
        train_backgrounds, heldout_backgrounds: background specs (see :func:`load_background`); must not share
            any photo, so held-out scores measure transfer to unseen scenes.
        cameras: image size, field of view and the range of object poses (:class:`FrameCameras`).
        seed: scene seed; train and held-out poses come from independent streams of it.
        base_dir: folder that relative background paths are relative to.

    Returns:
        :class:`FrameSet` whose frames hold background (H, W, 3), K, obj2cam (4, 4) float32, binary mask (H, W)
        and image = object composited over the background by the mask.
    """
    if per_background < 1:
        raise ValueError(f"per_background={per_background} must be >= 1")
    if not train_backgrounds:
        raise ValueError("train_backgrounds is empty; give at least one background for the optimisation frames")
    shared = sorted(set(train_backgrounds) & set(heldout_backgrounds))
    if shared:
        raise ValueError(f"backgrounds {shared} are in both train_backgrounds and heldout_backgrounds; held-out photos must be unseen")
    for name, specs in (("train_backgrounds", train_backgrounds), ("heldout_backgrounds", heldout_backgrounds)):
        if len(set(specs)) != len(specs):
            raise ValueError(f"{name} lists a background twice: {specs}")
    w, h = int(cameras.resolution[0]), int(cameras.resolution[1])
    fov_deg, distance, yaw_deg = cameras.fov_deg, cameras.distance, cameras.yaw_deg
    if not 0.0 < fov_deg < 180.0:
        raise ValueError(f"fov_deg={fov_deg} must be in (0, 180)")
    K = Intrinsics.from_fov(math.radians(fov_deg), w, h)
    renderer = MeshRenderer(mesh)
    bounds = np.asarray(mesh.bounds, dtype=np.float64)
    out: dict[str, list[Frame]] = {}
    for split, specs in (("train", train_backgrounds), ("heldout", heldout_backgrounds)):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), _SPLIT_STREAM[split]]))
        frames: list[Frame] = []
        for spec in specs:
            bg = load_background(spec, (w, h), base_dir=base_dir)
            for i in range(per_background):
                T = sample_object_pose(K, bounds, rng, distance=(float(distance[0]), float(distance[1])),
                                       max_tilt_deg=cameras.max_tilt_deg, yaw_deg=(float(yaw_deg[0]), float(yaw_deg[1])))
                rgb, mask, _ = renderer.render(K, T)
                frames.append(
                    Frame(background=bg, K=K, obj2cam=T.to(torch.float32), mask=mask, image=_composite(rgb, mask, bg), name=f"{_stem(spec)}_{i:02d}")
                )
        out[split] = frames
    return FrameSet(train=out["train"], heldout=out["heldout"])


class TextureRegion:
    """A region of an object's texture (a mask image in the texture's UV space) seen from any pose.

    ``region(K, obj2cam)`` renders the mesh with the mask as its texture (flat, unlit; pyrender's z-buffer
    hides the parts of the region the object itself occludes) and returns the (H, W) float mask of the pixels
    where the region is visible. The mask image may have any size (its UV layout must be the mesh texture's);
    white (> 0.5) marks the region.
    """

    def __init__(self, mesh: trimesh.Trimesh, mask_image: Image.Image, name: str = "") -> None:
        from codesign.data.procedural import mesh_texture

        mesh_texture(mesh)  # raises a clear error for a mesh without UVs
        grey = np.asarray(mask_image.convert("L"), dtype=np.float32) / 255.0
        if not (grey > 0.5).any():
            raise InputError(f"target mask {name or '(image)'} has no pixel above 0.5: nothing to find")
        rgb = Image.fromarray(np.repeat(np.round(grey * 255).astype(np.uint8)[..., None], 3, -1), "RGB")
        region = mesh.copy()
        region.visual = trimesh.visual.TextureVisuals(uv=np.asarray(mesh.visual.uv), image=rgb)
        self.renderer = MeshRenderer(region, "flat")
        self.name = name
        self.uv_fraction = float((grey > 0.5).mean())

    def __call__(self, K: Intrinsics, obj2cam: Tensor) -> Tensor:
        rgb, mask, _ = self.renderer.render(K, obj2cam)
        return ((rgb.mean(-1) > 0.5) & (mask > 0.5)).to(torch.float32)

    def attach(self, frames: list[Frame]) -> list[Frame]:
        """The frames with ``target`` set to the region at each frame's pose."""
        from dataclasses import replace

        return [replace(f, target=self(f.K, f.obj2cam)) for f in frames]


# ----------------------------------------------------------------------------------------------- disk format


def _atomic_write(path: Path, data: bytes) -> None:
    atomic_write_bytes(path, data)


def save_frames(frameset: FrameSet, folder: str | Path) -> Path:
    """Write frames as ``folder/frames.json`` + PNGs (see the module docs); returns the json's path.

    Images, backgrounds and masks are 8-bit PNGs: values already on 8-bit levels load back identical.
    Identical backgrounds are stored once.  Every file is written atomically, the json last.
    """
    folder = Path(folder)
    entries: list[dict[str, Any]] = []
    written_bg: dict[str, str] = {}
    used: set[str] = set()
    for split, frames in (("train", frameset.train), ("heldout", frameset.heldout)):
        for j, fr in enumerate(frames):
            stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", fr.name) or f"{split}_{j:03d}"
            base, k = stem, 1
            while stem in used:
                stem, k = f"{base}_{k}", k + 1
            used.add(stem)
            H, W = fr.K.height, fr.K.width
            if tuple(fr.background.shape) != (H, W, 3) or tuple(fr.mask.shape) != (H, W):
                raise ValueError(
                    f"save_frames: frame {fr.name!r} has background {tuple(fr.background.shape)} and mask "
                    f"{tuple(fr.mask.shape)}, but K is {W}x{H}"
                )
            bg_bytes = encode_png(fr.background, f"save_frames: background of frame {fr.name!r}")
            key = hashlib.sha1(bg_bytes).hexdigest()
            if key not in written_bg:
                rel = f"backgrounds/{stem}.png"
                _atomic_write(folder / rel, bg_bytes)
                written_bg[key] = rel
            entry: dict[str, Any] = {
                "name": fr.name,
                "split": split,
                "K": {"fx": fr.K.fx, "fy": fr.K.fy, "cx": fr.K.cx, "cy": fr.K.cy, "width": W, "height": H,
                      "distortion": list(fr.K.distortion)},
                "obj2cam": fr.obj2cam.detach().cpu().double().tolist(),
                "background": written_bg[key],
                "mask": f"masks/{stem}.png",
            }
            _atomic_write(folder / entry["mask"], encode_png(fr.mask, f"save_frames: mask of frame {fr.name!r}"))
            if fr.image is not None:
                entry["image"] = f"images/{stem}.png"
                _atomic_write(folder / entry["image"], encode_png(fr.image, f"save_frames: image of frame {fr.name!r}"))
            entries.append(entry)
    out = folder / "frames.json"
    _atomic_write(out, (json.dumps({"version": 1, "frames": entries}, indent=1, allow_nan=False) + "\n").encode())
    return out


def _read_png(folder: Path, rel: Any, where: str, what: str, channels: int) -> np.ndarray:
    if not isinstance(rel, str) or not rel:
        raise InputError(f"{where}: '{what}' must be a file path string, got {rel!r}")
    path = folder / rel
    if not path.is_file():
        raise MissingInputError(f"{where}: {what} file {path} does not exist")
    try:
        with Image.open(path) as im:
            im.load()
            arr = np.asarray(im.convert("L" if channels == 1 else "RGB"), dtype=np.float32) / 255.0
    except UnidentifiedImageError:
        raise InputError(f"{where}: {what} file {path} is not a readable image") from None
    return arr


def _intrinsics(k: Any, where: str) -> Intrinsics:
    if not isinstance(k, dict):
        raise InputError(f"{where}: 'K' must be an object with fx, fy, cx, cy, width, height")
    try:
        fx, fy, cx, cy = (float(k[n]) for n in ("fx", "fy", "cx", "cy"))
        width, height = int(k["width"]), int(k["height"])
        dist = tuple(float(c) for c in k.get("distortion", (0.0,) * 5))
    except KeyError as e:
        raise InputError(f"{where}: 'K' is missing {e.args[0]!r}") from None
    except (TypeError, ValueError):
        raise InputError(f"{where}: 'K' values must be numbers, got {k}") from None
    if len(dist) != 5:
        raise InputError(f"{where}: K.distortion must be [k1, k2, k3, p1, p2], got {list(dist)}")
    if not all(math.isfinite(x) for x in (fx, fy, cx, cy, *dist)) or fx <= 0 or fy <= 0 or width < 1 or height < 1:
        raise InputError(f"{where}: K needs finite positive fx, fy and a positive width, height; got {k}")
    return Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height, distortion=dist)  # type: ignore[arg-type]


def _pose(p: Any, where: str) -> Tensor:
    try:
        T = torch.tensor(p, dtype=torch.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: 'obj2cam' must be a 4x4 list of numbers") from None
    if T.shape != (4, 4):
        raise InputError(f"{where}: 'obj2cam' must be 4x4, got shape {tuple(T.shape)}")
    if not torch.isfinite(T).all():
        raise InputError(f"{where}: 'obj2cam' contains NaN or inf")
    R = T[:3, :3]
    if (R @ R.T - torch.eye(3, dtype=torch.float64)).abs().max() > 1e-4 or torch.det(R) < 0 or (T[3] - torch.tensor([0.0, 0, 0, 1], dtype=torch.float64)).abs().max() > 1e-9:
        raise InputError(f"{where}: 'obj2cam' is not a rigid transform (rotation must be orthonormal with det +1, last row 0 0 0 1)")
    return T.to(torch.float32)


def load_frames(folder: str | Path) -> FrameSet:
    """Read a frames folder written by :func:`save_frames` or by hand (see the module docs).

    Raises:
        FileNotFoundError: ``frames.json`` or a file it names is missing.
        ValueError: invalid JSON, unknown split, bad K, a non-rigid / non-finite pose, or images whose size is
            not K's; the message names the file and frame.
    """
    folder = Path(folder)
    path = folder / "frames.json" if folder.is_dir() or not folder.suffix else folder
    folder = path.parent
    if not path.is_file():
        raise MissingInputError(f"frames file {path} does not exist")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: invalid JSON ({e})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise InputError(f"{path}: need a JSON object with a non-empty 'frames' list")
    out: dict[str, list[Frame]] = {"train": [], "heldout": []}
    for i, e in enumerate(meta["frames"]):
        where = f"{path} frame {i}"
        if not isinstance(e, dict):
            raise InputError(f"{where}: each frame must be a JSON object")
        name = str(e.get("name", f"frame_{i:03d}"))
        where = f"{path} frame {i} ({name!r})"
        split = e.get("split", "train")
        if split not in out:
            raise InputError(f"{where}: split must be 'train' or 'heldout', got {split!r}")
        K = _intrinsics(e.get("K"), where)
        if "obj2cam" not in e:
            raise InputError(f"{where}: missing 'obj2cam' (4x4 object-to-camera pose, OpenGL camera axes)")
        T = _pose(e["obj2cam"], where)
        if "mask" not in e:
            raise InputError(f"{where}: missing 'mask' (8-bit object mask image)")
        mask = _read_png(folder, e["mask"], where, "mask", 1)
        image = _read_png(folder, e["image"], where, "image", 3) if e.get("image") is not None else None
        if e.get("background") is not None:
            background = _read_png(folder, e["background"], where, "background", 3)
        elif image is not None:
            background = image
        else:
            raise InputError(f"{where}: needs a 'background' or an 'image' photo")
        for what, arr in (("mask", mask), ("background", background), ("image", image)):
            if arr is not None and arr.shape[:2] != (K.height, K.width):
                raise InputError(f"{where}: {what} {e.get(what)!r} is {arr.shape[1]}x{arr.shape[0]} but K is {K.width}x{K.height}")
        out[split].append(
            Frame(
                background=torch.from_numpy(np.ascontiguousarray(background)),
                K=K,
                obj2cam=T,
                mask=torch.from_numpy(np.ascontiguousarray(mask)),
                image=None if image is None else torch.from_numpy(np.ascontiguousarray(image)),
                name=name,
            )
        )
    return FrameSet(train=out["train"], heldout=out["heldout"])
