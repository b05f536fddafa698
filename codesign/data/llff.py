"""LLFF forward-facing captures (``poses_bounds.npy`` + images), as NeRF loads them, and the inverse writer.

``poses_bounds.npy`` is an (N, 17) float array, one row per image in sorted file-name order: a 3x5 matrix
stored row-major, ``[R | t | hwf]`` whose rotation columns are the camera's (down, right, back) axes in
world coordinates, ``t`` the camera centre and ``hwf = (height, width, focal)`` of the full-resolution
images; then the near and far depth bounds of the scene in that view. The conversion to our OpenGL
camera-to-world (right, up, back) is NeRF's: ``x = right``, ``y = -down``, ``z = back``.

Like NeRF's loader, :func:`load_llff` by default rescales the scene so the nearest bound is
``1 / bd_factor`` (``bd_factor = 0.75``), which puts all content beyond the NDC near plane ``z = -1``, and
recentres the poses on their average pose (so the cameras look down ``-z``, as
:func:`codesign.geometry.rays.ndc_rays` assumes). Images come from ``images_{factor}/`` when that folder
exists, else from ``images/`` resized in memory (box filter). Every ``llffhold``-th image (``i % llffhold
== 0``) is held out as the test split, as in NeRF (NeRF-pytorch's ``llffhold = 8``).

Example:
    >>> import tempfile, pathlib
    >>> from PIL import Image
    >>> root = pathlib.Path(tempfile.mkdtemp()); (root / "images").mkdir()
    >>> for i in range(3):
    ...     Image.fromarray(np.zeros((8, 12, 3), np.uint8)).save(root / "images" / f"{i}.png")
    >>> c2w = torch.eye(4).repeat(3, 1, 1); c2w[:, 0, 3] = torch.arange(3.0)
    >>> _ = write_poses_bounds(c2w, [8, 12, 10.0], torch.tensor([[1.0, 5.0]] * 3), root / "poses_bounds.npy")
    >>> ds = load_llff(root, factor=1, split="all")
    >>> len(ds), ds.ndc, ds.intrinsics[0].width
    (3, True, 12)
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Literal, assert_never

import numpy as np
import torch
from torch import Tensor

from codesign.data.blender import read_image, resize_area
from codesign.data.types import ViewDataset
from codesign.geometry.camera import Intrinsics
from codesign.errors import InputError, MissingInputError
from codesign.io import atomic_write_bytes

__all__ = ["load_llff", "write_poses_bounds", "llff_split", "llff_to_c2w", "c2w_to_llff", "recenter_poses"]

_IMAGE_EXTS = {".png", ".jpg", ".jpeg"}


def llff_to_c2w(poses: np.ndarray) -> np.ndarray:
    """LLFF 3x5 (or 3x4) pose blocks (N, 3, >=4), axes (down, right, back) -> OpenGL c2w (N, 4, 4) float64."""
    poses = np.asarray(poses, dtype=np.float64)
    out = np.zeros((poses.shape[0], 4, 4), dtype=np.float64)
    out[:, :3, 0] = poses[:, :, 1]  # right
    out[:, :3, 1] = -poses[:, :, 0]  # up = -down
    out[:, :3, 2] = poses[:, :, 2]  # back
    out[:, :3, 3] = poses[:, :, 3]
    out[:, 3, 3] = 1.0
    return out


def c2w_to_llff(c2w: np.ndarray) -> np.ndarray:
    """OpenGL c2w (N, 4, 4) or (N, 3, 4) -> LLFF (N, 3, 4) blocks with axes (down, right, back); inverse of :func:`llff_to_c2w`."""
    c2w = np.asarray(c2w, dtype=np.float64)
    out = np.zeros((c2w.shape[0], 3, 4), dtype=np.float64)
    out[:, :, 0] = -c2w[:, :3, 1]
    out[:, :, 1] = c2w[:, :3, 0]
    out[:, :, 2] = c2w[:, :3, 2]
    out[:, :, 3] = c2w[:, :3, 3]
    return out


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def recenter_poses(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Express OpenGL c2w poses (N, 4, 4) in the frame of their average pose; returns (poses, average (4, 4)).

    The average pose (NeRF's ``poses_avg``) sits at the mean camera centre and looks along the mean viewing
    axis, with x orthogonal to the mean up vector: z = normalise(sum of z axes), x = normalise(up x z),
    y = z x x. After recentring it is the identity.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    centre = c2w[:, :3, 3].mean(0)
    z = _normalize(c2w[:, :3, 2].sum(0))
    up = c2w[:, :3, 1].sum(0)
    x = _normalize(np.cross(up, z))
    y = _normalize(np.cross(z, x))
    avg = np.eye(4)
    avg[:3, 0], avg[:3, 1], avg[:3, 2], avg[:3, 3] = x, y, z, centre
    return np.linalg.inv(avg)[None] @ c2w, avg


def llff_split(n: int, llffhold: int = 8) -> tuple[list[int], list[int]]:
    """(train, test) indices of ``n`` views: every ``llffhold``-th view (``i % llffhold == 0``) is test; 0 = none."""
    if llffhold < 0:
        raise ValueError(f"llffhold must be >= 0 (0 = no test views), got {llffhold}")
    test = [i for i in range(n) if llffhold > 0 and i % llffhold == 0]
    return [i for i in range(n) if i not in set(test)], test


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in _IMAGE_EXTS and not p.name.startswith("."))


def load_llff(
    folder: str | os.PathLike,
    factor: int | None = 8,
    llffhold: int = 8,
    split: Literal["train", "test", "all"] = "train",
    *,
    recenter: bool = True,
    bd_factor: float | None = 0.75,
) -> ViewDataset:
    """Load an LLFF capture folder (``poses_bounds.npy``, ``images/`` and optionally ``images_{factor}/``).

    Args:
        folder: the capture folder.
        factor: image downsampling factor (NeRF's default 8); None or 1 loads ``images/`` at full resolution.
        llffhold: every ``llffhold``-th image is a test view (0: no test views).
        split: ``"train"``, ``"test"`` or ``"all"``.
        recenter: express the poses in their average pose's frame (NeRF's ``recenter_poses``).
        bd_factor: rescale translations and bounds so the smallest near bound is ``1 / bd_factor``; None keeps
            the file's scale. (``recenter=False, bd_factor=None`` returns the file's poses exactly.)

    Returns:
        :class:`ViewDataset` with ``ndc=True``, ``near_far`` (N, 2) per-view bounds (in the rescaled units),
        intrinsics ``fx = focal * w / W``, ``fy = focal * h / H`` (NeRF's ``focal / factor``), principal point at
        the image centre, and names = image file names.

    Raises:
        FileNotFoundError: no ``poses_bounds.npy`` or no image folder.
        ValueError: malformed or non-finite ``poses_bounds.npy``, image count or size not matching it.
    """
    folder = Path(folder)
    pb = folder / "poses_bounds.npy"
    if not pb.is_file():
        raise MissingInputError(f"{pb} does not exist (expected an LLFF capture folder)")
    try:
        arr = np.load(pb, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise InputError(f"{pb}: not a readable .npy array ({e})") from None
    if arr.ndim != 2 or arr.shape[1] != 17 or arr.shape[0] == 0:
        raise InputError(f"{pb}: expected an (N, 17) array (3x5 pose + near, far per image), got shape {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise InputError(f"{pb}: contains NaN or inf")
    n = arr.shape[0]
    blocks = arr[:, :15].reshape(n, 3, 5)
    hwf = blocks[:, :, 4]
    bounds = arr[:, 15:17].copy()
    if (hwf <= 0).any():
        raise InputError(f"{pb}: image height, width and focal (column 5 of the 3x5 pose) must be > 0")
    if (bounds <= 0).any() or (bounds[:, 0] > bounds[:, 1]).any():
        raise InputError(f"{pb}: near/far bounds must satisfy 0 < near <= far")
    if isinstance(factor, bool) or (factor is not None and (not isinstance(factor, int) or factor < 1)):
        raise ValueError(f"load_llff: factor must be None or an integer >= 1, got {factor!r}")
    c2w = llff_to_c2w(blocks)
    R = c2w[:, :3, :3]
    ortho = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((ortho > 1e-4) | (np.linalg.det(R) <= 0))
    if bad.size:
        raise InputError(f"{pb}: pose {int(bad[0])} is not a rotation (|R^T R - I| = {ortho[bad[0]]:.3g}); poses must be rigid")

    # Same scene normalisation as NeRF: scale first (from the file's bounds), then recentre.
    if bd_factor is not None:
        if bd_factor <= 0:
            raise ValueError(f"load_llff: bd_factor must be > 0 or None, got {bd_factor}")
        sc = 1.0 / (bounds.min() * bd_factor)
        c2w[:, :3, 3] *= sc
        bounds *= sc
    if recenter:
        c2w, _ = recenter_poses(c2w)

    if split not in ("train", "test", "all"):
        raise ValueError(f"load_llff: split must be 'train', 'test' or 'all', got {split!r}")
    match split:
        case "train":
            idx = llff_split(n, llffhold)[0]
        case "test":
            idx = llff_split(n, llffhold)[1]
        case "all":
            idx = list(range(n))
        case _:
            assert_never(split)
    if not idx:
        raise InputError(f"load_llff: split {split!r} of {folder} is empty ({n} images, llffhold={llffhold})")

    full = folder / "images"
    small = folder / f"images_{factor}" if factor not in (None, 1) else None
    if small is not None and small.is_dir():
        img_dir, resize = small, False
    elif full.is_dir():
        img_dir, resize = full, factor not in (None, 1)
    else:
        want = f"{small} or {full}" if small is not None else str(full)
        raise MissingInputError(f"no image folder {want} in the LLFF capture")
    files = _image_files(img_dir)
    if len(files) != n:
        raise InputError(f"{img_dir}: {len(files)} images but {pb} has {n} poses; they must match one to one (sorted names)")

    images, Ks = [], []
    for i in idx:
        img = read_image(files[i])
        if img.shape[-1] == 1:
            img = np.repeat(img, 3, axis=-1)
        t = torch.from_numpy(np.ascontiguousarray(img[..., :3]))
        H_full, W_full, focal = (float(v) for v in hwf[i])
        if resize:
            h, w = round(t.shape[0] / factor), round(t.shape[1] / factor)  # type: ignore[operator]
            t = resize_area(t[None], h, w)[0]
        h, w = t.shape[:2]
        if abs(h - H_full * w / W_full) > 1.5:
            raise InputError(
                f"{files[i]}: image is {w}x{h} but {pb} gives {W_full:g}x{H_full:g}; the aspect ratios differ "
                "(rotated or cropped images?)"
            )
        if images and t.shape != images[0].shape:
            raise InputError(f"{files[i]}: image is {w}x{h} but the first image is {images[0].shape[1]}x{images[0].shape[0]}")
        images.append(t)
        Ks.append(Intrinsics(fx=focal * w / W_full, fy=focal * h / H_full, cx=w / 2.0, cy=h / 2.0, width=w, height=h))

    return ViewDataset(
        images=torch.stack(images).float(),
        intrinsics=Ks,
        c2w=torch.from_numpy(c2w[idx]).float(),
        names=[files[i].name for i in idx],
        ndc=True,
        near_far=torch.from_numpy(bounds[idx]).float(),
    )


def write_poses_bounds(
    c2w: Tensor | np.ndarray,
    hwf: Tensor | np.ndarray | list[float],
    near_far: Tensor | np.ndarray,
    path: str | os.PathLike,
) -> Path:
    """Write ``poses_bounds.npy`` (atomically) from OpenGL c2w poses; the inverse of :func:`load_llff`'s parsing.

    Args:
        c2w: (N, 4, 4) or (N, 3, 4) camera-to-world poses, OpenGL axes, rows in the sorted order of the images.
        hwf: (3,) or (N, 3) full-resolution image height, width and focal length (pixels).
        near_far: (N, 2) near and far depth bounds per view.
        path: the output file, or a folder (then ``folder/poses_bounds.npy``).

    Returns:
        The written path.
    """
    to_np = lambda x: x.detach().cpu().double().numpy() if isinstance(x, Tensor) else np.asarray(x, dtype=np.float64)  # noqa: E731
    c2w, hwf, near_far = to_np(c2w), to_np(hwf), to_np(near_far)
    if c2w.ndim != 3 or c2w.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"write_poses_bounds: c2w must be (N, 4, 4) or (N, 3, 4), got {c2w.shape}")
    n = c2w.shape[0]
    if hwf.shape == (3,):
        hwf = np.broadcast_to(hwf, (n, 3))
    if hwf.shape != (n, 3):
        raise ValueError(f"write_poses_bounds: hwf must be (3,) or ({n}, 3) [height, width, focal], got {hwf.shape}")
    if near_far.shape != (n, 2):
        raise ValueError(f"write_poses_bounds: near_far must be ({n}, 2), got {near_far.shape}")
    for name, a in (("c2w", c2w), ("hwf", hwf), ("near_far", near_far)):
        if not np.isfinite(a).all():
            raise ValueError(f"write_poses_bounds: {name} contains NaN or inf")
    blocks = np.concatenate([c2w_to_llff(c2w), hwf[:, :, None]], axis=2)  # (N, 3, 5)
    arr = np.concatenate([blocks.reshape(n, 15), near_far], axis=1)
    path = Path(path)
    if path.is_dir():
        path = path / "poses_bounds.npy"
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())
    return path
