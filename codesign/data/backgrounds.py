"""Background photos for scene frames: scikit-image's bundled photos (offline) or any image file.

A background spec is either ``"skimage:NAME"`` (one of :data:`SKIMAGE_BACKGROUNDS`, shipped inside the
scikit-image wheel, so nothing is downloaded) or an image file path (relative to ``base_dir``, the scene file's
folder).  The photo is centre-cropped to the requested aspect ratio and resized with an antialiasing (Lanczos)
filter; grey photos are repeated to RGB, alpha is dropped.

Example:
    >>> bg = load_background("skimage:coffee", size=(64, 48))
    >>> tuple(bg.shape), bg.dtype
    ((48, 64, 3), torch.float32)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError
from torch import Tensor

from codesign.errors import InputError, MissingInputError

__all__ = ["SKIMAGE_BACKGROUNDS", "load_background"]

SKIMAGE_BACKGROUNDS: tuple[str, ...] = (
    "astronaut",
    "brick",
    "camera",
    "cat",
    "chelsea",
    "clock",
    "coffee",
    "coins",
    "colorwheel",
    "grass",
    "gravel",
    "hubble_deep_field",
    "immunohistochemistry",
    "moon",
    "page",
    "retina",
    "rocket",
    "stereo_motorcycle",
    "text",
)
"""Photos in ``skimage.data`` that ship with the wheel (checked offline with scikit-image 0.26)."""


def _skimage_photo(name: str, spec: str) -> np.ndarray:
    if name not in SKIMAGE_BACKGROUNDS:
        raise InputError(f"unknown background {spec!r}: scikit-image photos are {', '.join(SKIMAGE_BACKGROUNDS)}")
    import skimage.data

    photo = getattr(skimage.data, name)()
    if isinstance(photo, tuple):  # stereo_motorcycle: (left, right, disparity)
        photo = photo[0]
    return np.asarray(photo)


def _file_photo(spec: str, base_dir: str | Path | None) -> np.ndarray:
    path = Path(spec).expanduser()
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    if not path.is_file():
        raise MissingInputError(f"background image {path} not found (spec {spec!r})")
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode in ("I;16", "I;16B", "I", "F"):
                raise InputError(f"background image {path} is {im.mode} (16-bit/float); save it as 8-bit RGB")
            return np.asarray(im.convert("RGB"))
    except UnidentifiedImageError:
        raise InputError(f"background image {path} is not a readable image file") from None


def _to_rgb_uint8(photo: np.ndarray, spec: str) -> np.ndarray:
    if photo.dtype == bool:
        photo = photo.astype(np.uint8) * 255
    if photo.dtype != np.uint8:
        raise InputError(f"background {spec!r} has dtype {photo.dtype}; need 8-bit")
    if photo.ndim == 2:
        photo = np.repeat(photo[..., None], 3, axis=-1)
    if photo.ndim != 3 or photo.shape[-1] not in (3, 4):
        raise InputError(f"background {spec!r} has shape {photo.shape}; need (H, W), (H, W, 3) or (H, W, 4)")
    return np.ascontiguousarray(photo[..., :3])


def load_background(spec: str, size: tuple[int, int] | list[int] = (128, 128), base_dir: str | Path | None = None) -> Tensor:
    """A background photo (H, W, 3) float32 sRGB in [0, 1], on 8-bit levels (k / 255).

    Args:
        spec: ``"skimage:NAME"`` or an image file path.
        size: (width, height) of the result.
        base_dir: folder that relative file paths are relative to.

    Raises:
        ValueError: unknown scikit-image name, unreadable image, bad size.
        FileNotFoundError: the image file does not exist.
    """
    w, h = int(size[0]), int(size[1])
    if w < 1 or h < 1:
        raise ValueError(f"background size {size} must be positive (width, height)")
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"background spec must be a non-empty string, got {spec!r}")
    if spec.startswith("skimage:"):
        photo = _skimage_photo(spec[len("skimage:") :], spec)
    else:
        photo = _file_photo(spec, base_dir)
    photo = _to_rgb_uint8(photo, spec)
    ph, pw = photo.shape[:2]
    # Centre crop to the target aspect ratio, then one antialiased resize.
    if pw * h > ph * w:
        cw, ch = max(1, round(ph * w / h)), ph
    else:
        cw, ch = pw, max(1, round(pw * h / w))
    x0, y0 = (pw - cw) // 2, (ph - ch) // 2
    im = Image.fromarray(photo[y0 : y0 + ch, x0 : x0 + cw])
    if (cw, ch) != (w, h):
        im = im.resize((w, h), Image.Resampling.LANCZOS)
    return torch.from_numpy(np.asarray(im, dtype=np.float32) / 255.0)
