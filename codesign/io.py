"""Atomic file writes, checkpoints and PNG encoding.

Every file the package writes goes through here: the bytes go to a temporary file in the same folder, are
flushed to disk, and the temporary file is renamed over the target with :func:`os.replace`, so a reader (or a
run killed half-way) sees either the old file or the complete new one, never a torn write.

Checkpoints are ``torch.save`` dictionaries of tensors and plain Python values; they are loaded with
``torch.load(weights_only=True)``, so a checkpoint cannot run code when it is opened.

Every PNG the package writes is encoded by :func:`encode_png` (float images in [0, 1] are clipped and rounded to
8 bits; uint8 / uint16 arrays and PIL images are written as they are).

Example:
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "ckpt.pt"
    >>> _ = save_checkpoint(p, {"step": 3, "w": torch.ones(2)})
    >>> load_checkpoint(p)["step"]
    3
"""

from __future__ import annotations

import io
import json
import os
import pickle
import re
import tempfile
from pathlib import Path
from typing import Any

import torch

from codesign.errors import InputError, MissingInputError

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_json", "save_checkpoint", "load_checkpoint",
           "encode_png", "remove_torn_writes"]

# The temporary file of an atomic write of NAME: ".NAME." + mkstemp's 8 random characters + ".tmp".
_TORN = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp$")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, fsync, ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp creates 0600 files; give the result the permissions a plain open() would (or the old file's).
        os.chmod(tmp, path.stat().st_mode & 0o777 if path.exists() else 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def remove_torn_writes(folder: str | os.PathLike) -> list[Path]:
    """Delete what atomic writes killed mid-way left under ``folder`` (their temporary files); return them.

    A process killed between :func:`tempfile.mkstemp` and :func:`os.replace` cannot clean up after itself, so a
    command that resumes a run folder calls this first. Only names of the form ``.NAME.XXXXXXXX.tmp`` are touched.
    """
    torn = sorted(p for p in Path(folder).rglob(".*.tmp") if p.is_file() and _TORN.match(p.name))
    for p in torn:
        p.unlink(missing_ok=True)
    return torn


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write a text file atomically."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int = 2) -> Path:
    """Write ``obj`` as JSON atomically (NaN/inf are rejected: they are not JSON)."""
    return atomic_write_text(path, json.dumps(obj, indent=indent, allow_nan=False, sort_keys=False) + "\n")


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Save a checkpoint dictionary (tensors, state dicts, numbers, strings, lists) atomically."""
    if not isinstance(state, dict):
        raise ValueError(f"checkpoint state for {path} must be a dict, got {type(state).__name__}")
    buf = io.BytesIO()
    torch.save(state, buf)
    return atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device | None = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` (``weights_only=True``: no code is executed)."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"checkpoint {path} does not exist; train first or pass resume=False")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, AttributeError, ImportError) as exc:
        # weights_only refuses anything but tensors and plain values: a truncated file, a file that is not a
        # torch checkpoint, or one holding arbitrary objects (which could run code when unpickled) ends here.
        kind = type(exc).__name__
        raise InputError(
            f"checkpoint {path} is not a codesign checkpoint of tensors and plain values ({kind}); it was refused "
            "unread (files are loaded with weights_only=True) - use a checkpoint written by codesign"
        ) from None
    if not isinstance(state, dict):
        raise InputError(f"checkpoint {path} does not hold a dict; was it written by codesign.io.save_checkpoint?")
    return state


def encode_png(image: Any, what: str = "image") -> bytes:
    """PNG bytes of an image: (H, W), (H, W, 3) or (H, W, 4).

    ``image`` is a float tensor or array in [0, 1] (clipped to [0, 1] and rounded to the nearest of 256 levels;
    NaN/inf raise ``ValueError`` naming ``what``), a uint8 or uint16 numpy array (written as it is), or a PIL image.
    """
    import numpy as np
    from PIL import Image

    if isinstance(image, Image.Image):
        pil = image
    else:
        a = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
        if a.ndim == 3 and a.shape[-1] == 1:
            a = a[..., 0]
        if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[-1] not in (3, 4)):
            raise ValueError(f"{what}: a PNG needs an (H, W), (H, W, 3) or (H, W, 4) image, got shape {a.shape}")
        if a.dtype not in (np.uint8, np.uint16):
            a = a.astype(np.float64)
            if not np.isfinite(a).all():
                raise ValueError(f"{what} contains NaN or inf")
            a = np.rint(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)
        elif a.dtype == np.uint16 and a.ndim != 2:
            raise ValueError(f"{what}: 16-bit PNGs are single-channel here, got shape {a.shape}")
        pil = Image.fromarray(a)
    buf = io.BytesIO()
    pil.save(buf, format="PNG")
    return buf.getvalue()
