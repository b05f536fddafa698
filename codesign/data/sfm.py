"""From raw photos to a posed dataset: structure from motion with pycolmap (COLMAP), and a synthetic check scene.

:func:`photos_to_dataset` runs COLMAP's classic pipeline on a folder of photos of one object:

1. SIFT features on the CPU (``pycolmap.extract_features``), one camera shared by every image
   (``PINHOLE``: fx, fy, cx, cy; ``OPENCV``: plus k1, k2, p1, p2);
2. matching: ``exhaustive`` (every pair; small sets) or ``sequential`` (each image against its next
   ``_OVERLAP`` (10) neighbours in name order; video frames), with geometric verification;
3. incremental mapping (``pycolmap.incremental_mapping``); the reconstruction with the most registered
   images is kept.

The dataset folder it writes (atomically: everything is built in a temporary folder beside ``out`` that
also holds the COLMAP database, then renamed into place):

* ``images/``: copies of the *registered* photos (file names kept);
* ``transforms.json`` (nerfstudio style, loads with :func:`codesign.data.blender.load_transforms`):
  ``camera_model``, ``fl_x, fl_y, cx, cy, w, h, k1, k2, p1, p2`` (``k3 = 0``), per frame ``file_path`` and
  ``transform_matrix`` (camera-to-world, **OpenGL axes**, our convention), optional ``mask_path``, and
  ``aabb``: the object's box from the sparse points (robust percentiles, padded);
* ``poses_bounds.npy`` (LLFF, loads with :func:`codesign.data.llff.load_llff`): one row per registered
  image in name order, ``hwf = (h, w, fl_x)``, near/far = the 0.1 / 99.9 percentiles of the depths of the
  sparse points seen in that image (LLFF's ``imgs2poses``); LLFF has no distortion, so with ``OPENCV`` the
  bounds file ignores k1..p2;
* ``masks/`` (with ``mask_dir`` or ``auto_masks``); ``sparse/`` (the COLMAP model, binary);
  ``unregistered.txt`` (one name a line; empty when all registered); ``sfm_summary.json``.

World frame: COLMAP's frame is arbitrary up to a similarity. It is re-expressed as ``x' = s (x - c)``:
``c`` is the *focus point*, the least-squares point nearest to every camera's optical axis (an object
capture looks at the object), and ``s`` makes the median camera distance to it 1. Camera axes are converted
from COLMAP's OpenCV world-to-camera ``[R | t]`` to OpenGL camera-to-world: ``c2w = inv([R | t]) diag(1, -1,
-1, 1)``. COLMAP and we both put pixel centres at +0.5, so fx, fy, cx, cy carry over unchanged.

Object points (for the aabb): with masks (given or automatic), the sparse points that project inside the
mask in at least half the images that see them; without masks, the points within ``_OBJECT_RADIUS`` (0.25) x
(median camera distance) of the focus point. The aabb spans their 1st..99th percentiles per axis, padded by 10 % of
its largest side.

Automatic masks (``auto_masks=True``, :mod:`codesign.data.automask`): GrabCut in each photo from the projected
points near the focus point, then again from the points those masks vote the object's (each one "surely object"),
then made consistent across the photos: a voxel hull of the object carved by the masks, each mask snapped
to its photo's edges within 3 px of the hull's projection, and its edge re-decided by closed-form matting
(:func:`~codesign.data.automask.matte_edges`). Photos larger than 512 px are segmented on downscaled copies
and the masks upsampled (:data:`~codesign.data.automask.WORK_SIZE`: a phone's 12 MP photos in minutes, not
hours). They fail when few sparse points land on the object, e.g. small or textureless objects in
low-resolution photos.

:func:`render_textured_room` synthesises the check scene: a textured mesh inside a room whose floor, walls
and ceiling carry photos (so SIFT has static texture to match), with exact poses and object masks.

Example:
    >>> # path = photos_to_dataset("photos/", "datasets/can", matcher="exhaustive", camera_model="OPENCV")
    >>> # ds = load_transforms(path)
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, assert_never

import numpy as np
import torch
import trimesh

from codesign.data.automask import WORK_SIZE, auto_masks as consistent_masks, grabcut_mask, project_opencv
from codesign.data.procedural import material_image
from codesign.io import atomic_write_bytes, encode_png
from codesign.data.llff import write_poses_bounds
from codesign.data.types import ViewDataset
from codesign.errors import InputError
from codesign.geometry.camera import Intrinsics

__all__ = [
    "Matcher",
    "CameraModel",
    "SfmSummary",
    "Room",
    "build_dataset",
    "photos_to_dataset",
    "grabcut_mask",
    "render_textured_room",
    "ROOM_TEXTURES",
]

Matcher = Literal["exhaustive", "sequential"]
CameraModel = Literal["PINHOLE", "OPENCV"]

_IMAGE_EXTS = (".png", ".jpg", ".jpeg")  # what load_llff reads back from images/
_MIN_IMAGES = 3
# COLMAP's TwoViewGeometryOptions.min_num_inliers: fewer inliers and a pair does not count as verified.
_MIN_INLIERS = 15
# Flips camera y and z: OpenCV camera axes <-> OpenGL camera axes.
_FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])
# Share of the object's extent added on every side of the aabb (sparse points never reach the silhouette).
_AABB_PAD = 0.1
# Per-axis percentiles of the object points that bound the aabb (drops stray triangulations).
_AABB_PCT = (1.0, 99.0)
# Sequential matching pairs each photo with this many next ones in name order.
_OVERLAP = 10
# Without masks, sparse points within this times the median camera distance of the focus point are the object's.
_OBJECT_RADIUS = 0.25
# SIFT works on photos downscaled to this longest side.
_MAX_IMAGE_SIZE = 3200
# COLMAP's random seed (RANSAC, mapper).
_SEED = 0


def _log(msg: str, verbose: bool) -> None:
    if verbose:
        print(f"[sfm] {msg}", file=sys.stderr, flush=True)


def _pycolmap():
    try:
        import pycolmap
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("structure from motion needs pycolmap: pip install pycolmap==4.2.1") from e
    return pycolmap


@dataclass
class SfmSummary:
    """What :func:`build_dataset` found and wrote.

    Attributes:
        transforms: path of ``transforms.json`` (in the final folder).
        folder: the dataset folder.
        n_images: photos given.
        registered: names of the registered photos (sorted).
        unregistered: names COLMAP could not register (sorted); also in ``unregistered.txt``.
        n_verified_pairs: image pairs that passed geometric verification.
        n_points: sparse 3D points of the kept reconstruction.
        n_models: reconstructions COLMAP made (the largest is kept).
        mean_reprojection_error: px, of the kept reconstruction.
        camera: the shared camera (``camera_model``, fl_x, fl_y, cx, cy, w, h, k1, k2, p1, p2).
        normalisation: ``{"centre": c, "scale": s}`` of ``x' = s (x - c)`` from COLMAP's frame.
        n_object_points: sparse points kept as the object's.
        masks: ``"none"``, ``"given"`` or ``"auto"``.
        seconds: wall time per stage.
    """

    transforms: Path
    folder: Path
    n_images: int
    registered: list[str]
    unregistered: list[str]
    n_verified_pairs: int
    n_points: int
    n_models: int
    mean_reprojection_error: float
    camera: dict[str, Any]
    normalisation: dict[str, Any]
    n_object_points: int
    masks: str
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def registered_fraction(self) -> float:
        return len(self.registered) / max(self.n_images, 1)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["transforms"], d["folder"] = str(self.transforms), str(self.folder)
        d["registered_fraction"] = self.registered_fraction
        return d


# ----------------------------------------------------------------------------------------------------------------
# Input checks


def _list_images(folder: Path) -> tuple[list[str], list[str]]:
    """(image names sorted, other files ignored) in ``folder`` (not recursive)."""
    if not folder.exists():
        raise InputError(f"image folder {folder} does not exist")
    if not folder.is_dir():
        raise InputError(f"{folder} is not a folder; give the folder that holds the photos")
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    images = [p.name for p in files if p.suffix.lower() in _IMAGE_EXTS]
    others = [p.name for p in files if p.suffix.lower() not in _IMAGE_EXTS]
    return images, others


def _image_sizes(folder: Path, names: list[str]) -> tuple[int, int]:
    """The common (width, height) of the photos, or raise naming the first that differs / cannot be read."""
    from PIL import Image, UnidentifiedImageError

    size = None
    for name in names:
        try:
            with Image.open(folder / name) as img:
                s = img.size
        except (UnidentifiedImageError, OSError) as e:
            raise InputError(f"photo {folder / name} cannot be read as an image ({e})") from None
        if size is None:
            size = s
        elif s != size:
            raise InputError(
                f"photo {folder / name} is {s[0]}x{s[1]} but {names[0]} is {size[0]}x{size[1]}; one shared camera "
                "needs photos of one size (resize or split the folder)"
            )
    assert size is not None
    return size


def _prepare_out(out: Path, force: bool) -> None:
    if out.exists():
        if not out.is_dir():
            raise InputError(f"output {out} exists and is not a folder")
        if any(out.iterdir()) and not force:
            raise InputError(f"output folder {out} is not empty; pass --force (force=True) to replace it")


def _move_into_place(staging: Path, out: Path) -> None:
    """Replace ``out`` by ``staging`` with renames on one file system (the old folder is deleted afterwards)."""
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}-{time.time_ns()}")
        os.replace(out, old)
    os.replace(staging, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ----------------------------------------------------------------------------------------------------------------
# Geometry helpers


def _focus_point(centres: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Least-squares point nearest to lines ``centres + t axes`` (N, 3): ``sum (I - a a^T) (p - c) = 0``."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c, a in zip(centres, axes):
        P = np.eye(3) - np.outer(a, a)
        A += P
        b += P @ c
    # Parallel axes leave A singular; lstsq then returns the minimum-norm solution (the centres' mean direction).
    return np.linalg.lstsq(A, b, rcond=None)[0]


def _camera_dict(cam, model: CameraModel) -> dict[str, Any]:
    p = [float(v) for v in cam.params]
    match model:
        case "PINHOLE":
            fx, fy, cx, cy = p
            k1 = k2 = p1 = p2 = 0.0
        case "OPENCV":
            fx, fy, cx, cy, k1, k2, p1, p2 = p
        case _:
            assert_never(model)
    return {"camera_model": model, "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": int(cam.width), "h": int(cam.height),
            "k1": k1, "k2": k2, "k3": 0.0, "p1": p1, "p2": p2}


# ----------------------------------------------------------------------------------------------------------------
# Masks


def _read_mask(path: Path, size: tuple[int, int]) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            m = np.asarray(img.convert("L"))
    except (UnidentifiedImageError, OSError) as e:
        raise InputError(f"mask file {path} cannot be read as an image ({e})") from None
    if (m.shape[1], m.shape[0]) != size:
        raise InputError(f"mask {path} is {m.shape[1]}x{m.shape[0]} but the photos are {size[0]}x{size[1]}")
    return m > 127


def _find_masks(mask_dir: Path, names: list[str]) -> dict[str, Path]:
    if not mask_dir.is_dir():
        raise InputError(f"mask folder {mask_dir} does not exist or is not a folder")
    by_stem: dict[str, Path] = {}
    for p in sorted(mask_dir.iterdir()):
        if p.is_file() and not p.name.startswith("."):
            by_stem.setdefault(p.stem, p)
    missing = [n for n in names if Path(n).stem not in by_stem]
    if missing:
        raise InputError(
            f"mask folder {mask_dir} has no mask for {len(missing)} of {len(names)} photos (first: {missing[0]}); "
            "masks need the photos' file stems"
        )
    return {n: by_stem[Path(n).stem] for n in names}


# ----------------------------------------------------------------------------------------------------------------
# The pipeline


def _check_modes(matcher: str, camera_model: str) -> None:
    if matcher not in ("exhaustive", "sequential"):
        raise InputError(f"matcher must be 'exhaustive' or 'sequential', got {matcher!r}")
    if camera_model not in ("PINHOLE", "OPENCV"):
        raise InputError(f"camera model must be 'PINHOLE' or 'OPENCV', got {camera_model!r}")


def _match(pycolmap, db: Path, matcher: Matcher) -> None:
    device = pycolmap.Device.cpu
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = _SEED
    match matcher:
        case "exhaustive":
            pycolmap.match_exhaustive(db, verification_options=verification, device=device)
        case "sequential":
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = _OVERLAP
            pairing.loop_detection = False  # needs a vocabulary tree file, which is never downloaded
            pycolmap.match_sequential(db, pairing_options=pairing, verification_options=verification, device=device)
        case _:
            assert_never(matcher)


def build_dataset(
    images: str | os.PathLike,
    out: str | os.PathLike,
    *,
    matcher: Matcher = "exhaustive",
    camera_model: CameraModel = "OPENCV",
    mask_dir: str | os.PathLike | None = None,
    auto_masks: bool = False,
    force: bool = False,
    verbose: bool = True,
) -> SfmSummary:
    """Structure from motion on a folder of photos -> posed dataset folder; see the module doc for what is written.

    Args:
        images: folder of photos (``.png``/``.jpg``/``.jpeg``, one size; other files are ignored).
        out: dataset folder to create (must be absent or empty unless ``force``).
        matcher: ``"exhaustive"`` or ``"sequential"`` (the next ``_OVERLAP`` images in name order).
        camera_model: ``"PINHOLE"`` or ``"OPENCV"``, one camera shared by all photos.
        mask_dir: folder of object masks with the photos' file stems (white = object).
        auto_masks: estimate masks (:func:`codesign.data.automask.auto_masks`: GrabCut, made consistent across
            the photos, edges matted; ignored when ``mask_dir`` is given).
        verbose: print stage lines to stderr (and progress bars).

    Raises:
        InputError: no such folder, fewer than 3 photos, photos of different sizes, masks missing, ``out`` not
            empty, or too little overlap (no verified pairs / fewer than 3 images registered), saying what was
            found.
    """
    pycolmap = _pycolmap()
    _check_modes(matcher, camera_model)
    src, out = Path(images), Path(out)
    names, others = _list_images(src)
    if len(names) < _MIN_IMAGES:
        extra = f" ({len(others)} other files ignored: only {', '.join(_IMAGE_EXTS)} are read)" if others else ""
        raise InputError(f"found {len(names)} photos in {src}{extra}; structure from motion needs at least {_MIN_IMAGES}")
    size = _image_sizes(src, names)
    _prepare_out(out, force)
    masks_given = None if mask_dir is None else _find_masks(Path(mask_dir), names)
    seconds: dict[str, float] = {}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.sfm-", dir=out.parent))
    old_level = pycolmap.logging.minloglevel
    if not verbose:
        pycolmap.logging.minloglevel = 2  # warnings and errors only
    try:
        db = tmp / "database.db"
        staging = tmp / "dataset"
        staging.mkdir()
        _log(f"{len(names)} photos {size[0]}x{size[1]} in {src}; features (SIFT, CPU) ...", verbose)
        t0 = time.perf_counter()
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.max_image_size = _MAX_IMAGE_SIZE
        pycolmap.extract_features(db, src, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
        seconds["features"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        _log(f"matching ({matcher}) ...", verbose)
        _match(pycolmap, db, matcher)
        seconds["matching"] = time.perf_counter() - t0
        with pycolmap.Database.open(db) as database:
            n_kp = [database.num_keypoints_for_image(im.image_id) for im in database.read_all_images()]
            # Pairs that failed verification are stored too (with 0 inliers): count those that passed.
            _, inliers = database.read_two_view_geometry_num_inliers()
            inliers = [int(v) for v in inliers if int(v) >= _MIN_INLIERS]
            n_pairs, n_inl = len(inliers), int(sum(inliers))
        _log(f"{int(np.median(n_kp)) if n_kp else 0} keypoints per photo (median), {n_pairs} verified pairs, "
             f"{n_inl} inlier matches", verbose)
        if n_pairs == 0:
            raise InputError(
                f"{len(names)} photos in {src}, {int(np.median(n_kp)) if n_kp else 0} keypoints per photo, but no "
                "pair of photos matched (0 verified pairs, 0 registered): do the photos overlap?"
            )
        t0 = time.perf_counter()
        _log("incremental mapping ...", verbose)
        options = pycolmap.IncrementalPipelineOptions()
        options.random_seed = _SEED
        options.min_model_size = _MIN_IMAGES
        sparse_all = tmp / "sparse_all"
        sparse_all.mkdir()
        models = pycolmap.incremental_mapping(db, src, sparse_all, options=options)
        seconds["mapping"] = time.perf_counter() - t0
        if not models:
            raise InputError(
                f"{len(names)} photos in {src}, {n_pairs} verified pairs ({n_inl} inlier matches), but 0 registered "
                "(no initial pair with enough matches and parallax): take more, overlapping photos from distinct viewpoints"
            )
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        n_reg = rec.num_reg_images()
        if n_reg < _MIN_IMAGES:
            raise InputError(
                f"{len(names)} photos in {src}, {n_pairs} verified pairs, only {n_reg} registered; need >= {_MIN_IMAGES}"
            )
        t0 = time.perf_counter()
        summary = _write(rec, src, names, staging, camera_model, masks_given, auto_masks, verbose)
        seconds["writing"] = time.perf_counter() - t0
        summary.update(n_images=len(names), n_verified_pairs=n_pairs, n_models=len(models))
        result = SfmSummary(transforms=out / "transforms.json", folder=out, seconds=seconds, **summary)
        atomic_write_bytes(staging / "sfm_summary.json", (json.dumps(result.as_dict(), indent=2) + "\n").encode())
        _move_into_place(staging, out)
    finally:
        pycolmap.logging.minloglevel = old_level
        shutil.rmtree(tmp, ignore_errors=True)
    _log(f"registered {len(result.registered)}/{len(names)} photos, {result.n_points} points, mean reprojection error "
         f"{result.mean_reprojection_error:.3f} px -> {out}", verbose)
    if result.unregistered:
        _log(f"NOT registered ({len(result.unregistered)}): {', '.join(result.unregistered)}", verbose)
    return result


def _write(rec, src: Path, names: list[str], staging: Path, camera_model: CameraModel,
           masks_given: dict[str, Path] | None, auto_masks: bool, verbose: bool) -> dict[str, Any]:
    """Convert the kept reconstruction and write the dataset into ``staging``; returns SfmSummary fields."""
    from tqdm import tqdm

    if rec.num_cameras() != 1:
        raise RuntimeError(f"COLMAP made {rec.num_cameras()} cameras although one shared camera was requested")
    cam = next(iter(rec.cameras.values()))
    cam_meta = _camera_dict(cam, camera_model)
    size = (cam_meta["w"], cam_meta["h"])  # the shared camera's: the photos' (one size, checked)
    Kcv = np.array([[cam_meta["fl_x"], 0, cam_meta["cx"]], [0, cam_meta["fl_y"], cam_meta["cy"]], [0, 0, 1.0]])
    dist = (cam_meta["k1"], cam_meta["k2"], cam_meta["p1"], cam_meta["p2"])
    by_name = {img.name: img for img in rec.images.values() if img.has_pose}
    registered = [n for n in names if n in by_name]
    unregistered = [n for n in names if n not in by_name]

    # Poses in COLMAP's frame: world-to-camera (OpenCV) per registered image.
    w2c_cv = np.stack([np.vstack([by_name[n].cam_from_world().matrix(), [0, 0, 0, 1.0]]) for n in registered])
    c2w_cv = np.linalg.inv(w2c_cv)
    centres, axes = c2w_cv[:, :3, 3], c2w_cv[:, :3, 2]
    focus = _focus_point(centres, axes)
    dists = np.linalg.norm(centres - focus, axis=1)
    scale = 1.0 / float(np.median(dists))

    pid = np.array(sorted(rec.point3D_ids()), dtype=np.int64)
    xyz = np.stack([rec.point3D(int(i)).xyz for i in pid]) if len(pid) else np.zeros((0, 3))
    index = {int(p): k for k, p in enumerate(pid)}
    seen: list[np.ndarray] = []  # per registered image: indices of the points it observes
    for n in registered:
        ids = [index[int(p.point3D_id)] for p in by_name[n].get_observation_points2D() if int(p.point3D_id) in index]
        seen.append(np.asarray(ids, dtype=np.int64))

    # Object points: inside the masks (given, or automatic from the points near the focus point) in >= half the
    # images that see them.
    radius_pts = np.linalg.norm(xyz - focus, axis=1) <= _OBJECT_RADIUS * float(np.median(dists))
    w, h = size

    def object_points(masks: list[np.ndarray]) -> np.ndarray:
        votes, counts = np.zeros(len(xyz)), np.zeros(len(xyz))
        for k in range(len(registered)):
            ids = seen[k]
            uv, z = project_opencv(Kcv, dist, w2c_cv[k], xyz[ids])
            u = np.clip(np.floor(uv[:, 0]).astype(int), 0, w - 1)
            v = np.clip(np.floor(uv[:, 1]).astype(int), 0, h - 1)
            votes[ids] += masks[k][v, u] & (z > 0)
            counts[ids] += 1
        return (counts > 0) & (votes >= 0.5 * counts)

    def object_box(obj_pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if len(obj_pts) >= 4:
            return np.percentile(obj_pts, _AABB_PCT[0], axis=0), np.percentile(obj_pts, _AABB_PCT[1], axis=0)
        r = _OBJECT_RADIUS * float(np.median(dists))  # too few object points: a box about the focus point
        return focus - r, focus + r

    def padded(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        pad = _AABB_PAD * float(np.max(hi - lo))
        return np.stack([lo - pad, hi + pad])

    masks: list[np.ndarray] | None = None
    if masks_given is not None:
        masks = [_read_mask(masks_given[n], size) for n in registered]
    elif auto_masks:
        from PIL import Image

        def load(k: int) -> np.ndarray:
            with Image.open(src / registered[k]) as img:
                return np.asarray(img.convert("RGB"))

        if max(w, h) > WORK_SIZE:
            _log(f"automatic masks: the {w}x{h} photos are segmented downscaled to {WORK_SIZE} px (longest side), "
                 "the masks upsampled", verbose)
        masks = consistent_masks(load, Kcv, dist, w2c_cv, xyz[radius_pts],
                                 lambda first: xyz[object_points(first)], lambda pts: padded(*object_box(pts)),
                                 progress=lambda it: tqdm(it, desc="auto masks (GrabCut)", disable=not verbose,
                                                          file=sys.stderr))
    obj = object_points(masks) if masks is not None else radius_pts
    lo, hi = object_box(xyz[obj])
    aabb = (padded(lo, hi) - focus) * scale

    # Near / far per image (LLFF's imgs2poses), in the normalised frame.
    near_far = np.zeros((len(registered), 2))
    for k in range(len(registered)):
        ids = seen[k]
        z = (xyz[ids] @ w2c_cv[k, :3, :3].T + w2c_cv[k, :3, 3])[:, 2] if len(ids) else np.zeros(0)
        z = z[z > 0]
        if len(z) == 0:
            raise RuntimeError(f"registered image {registered[k]} sees no sparse point in front of it")
        near_far[k] = np.percentile(z, 0.1) * scale, np.percentile(z, 99.9) * scale

    # Normalised OpenGL c2w.
    c2w = c2w_cv @ _FLIP_YZ
    c2w[:, :3, 3] = (c2w[:, :3, 3] - focus) * scale

    (staging / "images").mkdir()
    if masks is not None:
        (staging / "masks").mkdir()
    frames = []
    for k, n in enumerate(tqdm(registered, desc="writing frames", disable=not verbose, file=sys.stderr)):
        shutil.copy2(src / n, staging / "images" / n)
        frame: dict[str, Any] = {"file_path": f"images/{n}", "transform_matrix": c2w[k].tolist(),
                                 "colmap_image_id": int(by_name[n].image_id)}
        if masks is not None:
            stem = Path(n).stem
            atomic_write_bytes(staging / "masks" / f"{stem}.png", encode_png(masks[k].astype(np.uint8) * 255))
            frame["mask_path"] = f"masks/{stem}.png"
        frames.append(frame)
    normalisation = {"centre": focus.tolist(), "scale": scale,
                     "note": "x_dataset = scale * (x_colmap - centre); camera axes OpenGL (COLMAP: OpenCV)"}
    meta: dict[str, Any] = dict(cam_meta)
    meta.update(aabb=aabb.tolist(), sfm_normalisation=normalisation, frames=frames)
    atomic_write_bytes(staging / "transforms.json", (json.dumps(meta, indent=2, allow_nan=False) + "\n").encode())
    write_poses_bounds(c2w, [size[1], size[0], cam_meta["fl_x"]], near_far, staging / "poses_bounds.npy")
    atomic_write_bytes(staging / "unregistered.txt", "".join(f"{n}\n" for n in unregistered).encode())
    (staging / "sparse").mkdir()
    rec.write_binary(str(staging / "sparse"))
    return dict(
        registered=registered, unregistered=unregistered, n_points=int(len(xyz)),
        mean_reprojection_error=float(rec.compute_mean_reprojection_error()), camera=cam_meta,
        normalisation=normalisation, n_object_points=int(obj.sum()),
        masks="given" if masks_given is not None else ("auto" if auto_masks else "none"),
    )


def photos_to_dataset(
    images: str | os.PathLike,
    out: str | os.PathLike,
    *,
    matcher: str = "exhaustive",
    camera_model: str = "OPENCV",
    mask_dir: str | os.PathLike | None = None,
    auto_masks: bool = False,
    force: bool = False,
    verbose: bool = True,
) -> Path:
    """:func:`build_dataset` for the CLI: returns the path of the written ``transforms.json``."""
    _check_modes(matcher, camera_model)
    return build_dataset(images, out, matcher=matcher, camera_model=camera_model, mask_dir=mask_dir,  # type: ignore[arg-type]
                         auto_masks=auto_masks, force=force, verbose=verbose).transforms


# ----------------------------------------------------------------------------------------------------------------
# Synthetic check scene: a textured object in a textured room


ROOM_TEXTURES: tuple[str, ...] = ("skimage:gravel", "skimage:brick", "skimage:coffee", "skimage:chelsea",
                                  "skimage:astronaut", "skimage:rocket")
"""Background photos on the room's floor, four walls and ceiling (scikit-image ships them: nothing downloaded)."""

TABLE_TEXTURES: tuple[str, ...] = ("skimage:text", "skimage:grass")
"""The table's slab and legs (:func:`render_textured_room` with ``Room.table_height`` > 0)."""

_FOV_DEG = 40.0  # the check scene's camera field of view


@dataclass(frozen=True)
class Room:
    """The textured room (and optional table) around the object in :func:`render_textured_room`."""

    half_size: float = 0.6
    """The room is ``2 half_size`` wide around the object and ``2 half_size`` high."""
    texture_size: int = 512
    """Side in pixels of the photos on the room's faces (the table's slab: the same; its legs: a quarter)."""
    table_height: float = 0.0
    """With > 0 the object stands on a table whose top is this far above the room's floor."""
    table_half_size: float = 0.15
    """The table's slab is ``2 table_half_size`` wide."""


def _room_quads(lo: np.ndarray, hi: np.ndarray, textures: tuple[str, ...], texture_size: int) -> list[trimesh.Trimesh]:
    """Six textured quads (floor, 4 walls, ceiling) of the box [lo, hi], each with its own photo."""
    from PIL import Image

    from codesign.data.backgrounds import load_background

    x0, y0, z0 = lo
    x1, y1, z1 = hi
    corners = [  # each quad: 4 corners in (u, v) = (0,0), (1,0), (1,1), (0,1) order
        [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0)],  # floor
        [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],  # wall y = y0
        [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)],  # wall x = x1
        [(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)],  # wall y = y1
        [(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)],  # wall x = x0
        [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],  # ceiling
    ]
    quads = []
    for k, c in enumerate(corners):
        photo = load_background(textures[k % len(textures)], size=(texture_size, texture_size))
        image = Image.fromarray((photo.numpy() * 255.0).round().astype(np.uint8))
        uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
        visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
        quads.append(trimesh.Trimesh(vertices=np.asarray(c, dtype=np.float64), faces=[[0, 1, 2], [0, 2, 3]],
                                     visual=visual, process=False))
    return quads


def _pyrender_primitive(pyrender, mesh: trimesh.Trimesh):
    image = material_image(mesh)
    if image is None:
        raise ValueError("mesh has no texture image")
    tex = pyrender.Texture(source=np.ascontiguousarray(np.asarray(image.convert("RGB"))), source_channels="RGB")
    material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], baseColorTexture=tex,
                                                  metallicFactor=0.0, roughnessFactor=1.0, doubleSided=True)
    return pyrender.Mesh([pyrender.Primitive(
        positions=np.asarray(mesh.vertices, dtype=np.float32), texcoord_0=np.asarray(mesh.visual.uv, dtype=np.float32),
        indices=np.asarray(mesh.faces, dtype=np.uint32), material=material)])


def render_textured_room(
    mesh: trimesh.Trimesh,
    *,
    count: int = 40,
    resolution: tuple[int, int] = (256, 256),
    distance: float = 0.3,
    seed: int = 0,
    elevation_range: tuple[float, float] = (10.0, 70.0),
    room: Room = Room(),
) -> ViewDataset:
    """Views of a textured mesh standing on the floor of a textured room (unlit texture colours, pyrender).

    The object's box centre is the look-at point; cameras (40 degree field of view) sit at ``distance`` on a
    golden-angle spiral over ``elevation_range`` degrees above the horizon. The room is a box
    ``2 room.half_size`` wide around the object, floor at the object's lowest point, ceiling ``2 room.half_size``
    above the floor, each face showing one of :data:`ROOM_TEXTURES`. With ``room.table_height`` > 0 the object
    stands on a table instead: a slab ``2 room.table_half_size`` wide and 2 cm thick whose top is at the object's
    lowest point, on four 3 cm legs, the room's floor ``room.table_height`` below the top (ceiling still
    ``2 room.half_size`` above the floor); the slab's faces show ``TABLE_TEXTURES[0]``, the legs
    ``TABLE_TEXTURES[1]``.

    Returns:
        :class:`ViewDataset`: images (N, H, W, 3) with the room (8-bit levels), ``masks`` of the object only,
        ``depths`` of the object, exact c2w (OpenGL), names ``r_000.png`` ..., the mesh's padded aabb.
    """
    from codesign.data.procedural import mesh_aabb
    from codesign.data.synth import import_pyrender, look_at, offscreen_renderer

    pyrender = import_pyrender()
    if count < 1:
        raise ValueError(f"count={count} must be >= 1")
    w, h = int(resolution[0]), int(resolution[1])
    bounds = np.asarray(mesh.bounds, dtype=np.float64)
    centre = bounds.mean(0)
    room_half_size, texture_size, table_height, table_half_size = (room.half_size, room.texture_size,
                                                                   room.table_height, room.table_half_size)
    if table_height < 0 or (table_height > 0 and not 0 < table_half_size < room_half_size):
        raise ValueError(f"need table_height >= 0 and 0 < table_half_size < room_half_size, got {table_height}, "
                         f"{table_half_size}, {room_half_size}")
    floor = bounds[0, 2] - table_height
    lo = np.array([centre[0] - room_half_size, centre[1] - room_half_size, floor])
    hi = np.array([centre[0] + room_half_size, centre[1] + room_half_size, floor + 2.0 * room_half_size])
    scene = pyrender.Scene(bg_color=(0.0, 0.0, 0.0, 1.0), ambient_light=(0.0, 0.0, 0.0))
    obj_node = scene.add(_pyrender_primitive(pyrender, mesh))
    quads = _room_quads(lo, hi, ROOM_TEXTURES, texture_size)
    if table_height > 0:
        top, th, leg = bounds[0, 2], min(0.02, table_height / 2), 0.03
        c, a = centre[:2], table_half_size
        quads += _room_quads(np.array([c[0] - a, c[1] - a, top - th]), np.array([c[0] + a, c[1] + a, top]),
                             TABLE_TEXTURES[:1], texture_size)
        for sx in (-1, 1):
            for sy in (-1, 1):
                p = c + np.array([sx, sy]) * (a - leg)
                quads += _room_quads(np.array([p[0] - leg / 2, p[1] - leg / 2, floor]),
                                     np.array([p[0] + leg / 2, p[1] + leg / 2, top - th]),
                                     TABLE_TEXTURES[1:2], texture_size // 4)
    for q in quads:
        scene.add(_pyrender_primitive(pyrender, q))
    K = Intrinsics.from_fov(math.radians(_FOV_DEG), w, h)
    cam = pyrender.IntrinsicsCamera(fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy, znear=0.01,
                                    zfar=8.0 * room_half_size + table_height)
    cam_node = scene.add(cam, pose=np.eye(4))
    renderer = offscreen_renderer(w, h)  # the package's one GL context (see codesign.data.synth)
    rng = np.random.default_rng(seed)
    spin = rng.uniform(0.0, 2.0 * math.pi)
    golden = math.pi * (3.0 - math.sqrt(5.0))
    e0, e1 = (math.radians(v) for v in elevation_range)
    images = np.empty((count, h, w, 3), np.float32)
    masks = np.empty((count, h, w), np.float32)
    depths = np.empty((count, h, w), np.float32)
    c2ws = torch.empty((count, 4, 4), dtype=torch.float32)
    for i in range(count):
        s = (i + 0.5) / count
        elev = math.asin(math.sin(e0) + s * (math.sin(e1) - math.sin(e0)))  # even on the sphere's band
        az = spin + golden * i
        d = np.array([math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)])
        c2w = look_at(torch.from_numpy(centre + distance * d), torch.from_numpy(centre))
        scene.set_pose(cam_node, c2w.numpy())
        color, _ = renderer.render(scene, flags=pyrender.RenderFlags.FLAT)
        seg, depth = renderer.render(scene, flags=pyrender.RenderFlags.SEG, seg_node_map={obj_node: (255, 255, 255)})
        m = (np.asarray(seg)[..., 0] > 0) & (np.asarray(depth) > 0)
        images[i] = np.asarray(color[..., :3], np.float32) / 255.0
        masks[i] = m
        depths[i] = np.asarray(depth, np.float32) * m
        c2ws[i] = c2w.float()
    return ViewDataset(
        images=torch.from_numpy(images), intrinsics=[K] * count, c2w=c2ws, masks=torch.from_numpy(masks),
        depths=torch.from_numpy(depths), names=[f"r_{i:03d}.png" for i in range(count)], aabb=mesh_aabb(mesh),
    )
