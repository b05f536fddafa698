"""Tiny inputs (good and bad) made on the fly in ``tmp_path`` for the reliability tests.

Nothing binary is committed: scene files, datasets, meshes, estimator cards and ONNX graphs are written here
at test time, small enough to load in well under a second. ``base_checkpoint`` writes a base-field checkpoint
that needs no training (a fast grid field whose density is a constant inside the object's box), so the
co-design stages can be exercised in seconds.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "REPO",
    "tiny_tables",
    "write_scene",
    "tree_digest",
    "earlier_run",
    "base_checkpoint",
    "write_transforms_dataset",
    "write_llff",
    "write_frames",
    "write_mesh_without_uv",
    "write_onnx",
    "onnx_identity_model",
    "onnx_nan_model",
    "write_card",
    "codesign_subprocess",
    "cached_base_checkpoint",
]

REPO = Path(__file__).resolve().parents[1]


def tiny_tables(**override: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Scene tables for a run that takes seconds: 12 views at 32², 48² frames, one frame per background."""
    tables: dict[str, dict[str, Any]] = {
        "scene": {"name": "tiny", "seed": 0},
        "object": {"mesh": "procedural:can"},
        "views": {"count": 12, "resolution": [32, 32], "heldout_every": 6},
        "frames": {"resolution": [48, 48], "per_background": 1, "train_backgrounds": ["skimage:coffee"],
                   "heldout_backgrounds": ["skimage:rocket"]},
        "estimator": {"card": "zoo:tinyseg"},
        "train": {"max_seconds": 5.0, "batch_rays": 512, "n_samples": 16},
        "optimize": {"steps": 3, "batch_frames": 1, "jitter_variants": 1},
        "crosscheck": {"enabled": False, "spp": 1, "max_frames": 1},
    }
    for sec, kv in override.items():
        if kv is None:
            tables.pop(sec, None)
        else:
            tables.setdefault(sec, {}).update(kv)
    return tables


def write_scene(folder: Path, name: str = "scene.toml", text: str | None = None, **override: dict[str, Any]) -> Path:
    """Write a scene TOML (``text`` verbatim, else :func:`tiny_tables` with ``override``); returns its path."""
    import tomli_w

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(text if text is not None else tomli_w.dumps(tiny_tables(**override)), encoding="utf-8")
    return path


def tree_digest(folder: Path) -> dict[str, str]:
    """Relative path → sha256 of every file under ``folder`` (names of folders included as ``/``)."""
    out: dict[str, str] = {}
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder).as_posix()
        out[rel] = "/" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def earlier_run(folder: Path) -> Path:
    """An earlier, completed run folder with a sentinel file (to check a failing command leaves it alone)."""
    folder.mkdir(parents=True)
    (folder / "run.json").write_text(json.dumps({"status": "complete", "stages": {"base": True}}))
    (folder / "metrics.json").write_text(json.dumps({"heldout": {"after": {"iou": 0.5}}}))
    (folder / "checkpoints").mkdir()
    (folder / "checkpoints" / "sentinel.bin").write_bytes(os.urandom(256))
    return folder


def base_checkpoint(path: Path, density_bias: float = 5.0) -> Path:
    """A base-field checkpoint (``codesign train`` format) without training: constant density in the can's box.

    With ``density_bias = 5`` the field is an opaque box around the procedural can (σ = e⁵ per metre);
    with a large negative bias it is empty.
    """
    import torch

    from codesign import pipeline
    from codesign.data.procedural import load_mesh, mesh_aabb

    aabb = mesh_aabb(load_mesh("procedural:can"))
    torch.manual_seed(0)
    field = pipeline.make_field("fast", aabb)
    with torch.no_grad():
        field.density_net[2].bias[0] = float(density_bias)
    return pipeline.save_base(path, pipeline.BaseModel(field.eval(), "fast", None, 16, 0), aabb)


def _png(path: Path, arr: np.ndarray) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr).save(path)


def _pose(angle: float, dist: float = 2.0) -> list[list[float]]:
    """Camera-to-world (OpenGL) on a circle in the xz-plane, looking at the origin."""
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = [dist * s, 0.0, dist * c]
    return T.tolist()


def write_transforms_dataset(folder: Path, n: int = 3, size: int = 8, *, drop: str | None = None,
                             bad_pose: bool = False, odd_size: bool = False) -> Path:
    """A nerfstudio ``transforms.json`` with ``n`` RGBA images; optional defects. Returns the json's path.

    ``drop``: remove this key from the first frame (e.g. ``transform_matrix``) or the top level (``frames``);
    ``bad_pose``: a NaN in the first pose; ``odd_size``: the last image is one pixel wider.
    """
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    frames = []
    for i in range(n):
        w = size + (1 if odd_size and i == n - 1 else 0)
        img = np.concatenate([rng.integers(0, 256, (size, w, 3)), np.full((size, w, 1), 255)], -1).astype(np.uint8)
        _png(folder / "images" / f"{i:03d}.png", img)
        frames.append({"file_path": f"images/{i:03d}.png", "transform_matrix": _pose(2 * np.pi * i / n)})
    if bad_pose:
        frames[0]["transform_matrix"][0][3] = float("nan")
    meta: dict[str, Any] = {"camera_angle_x": 0.7, "frames": frames}
    if drop == "frames":
        meta.pop("frames")
    elif drop is not None:
        frames[0].pop(drop)
    path = folder / "transforms.json"
    path.write_text(json.dumps(meta))  # NaN is written as the bare token NaN, which Python's json reads back
    return path


def write_llff(folder: Path, n: int = 3, columns: int = 17, size: int = 8) -> Path:
    """An LLFF folder: ``poses_bounds.npy`` with ``columns`` columns (17 is valid) and ``n`` images."""
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(n):
        pose = np.eye(3, 4)
        pose[:, 3] = [0.1 * i, 0.0, 0.0]
        hwf = np.array([[size], [size], [size * 1.2]])
        rows.append(np.concatenate([np.concatenate([pose, hwf], 1).ravel(), [1.0, 10.0]]))
    arr = np.stack(rows)[:, :columns] if columns <= 17 else np.pad(np.stack(rows), ((0, 0), (0, columns - 17)))
    np.save(folder / "poses_bounds.npy", arr)
    rng = np.random.default_rng(0)
    for i in range(n):
        _png(folder / "images" / f"{i:03d}.png", rng.integers(0, 256, (size, size, 3)).astype(np.uint8))
    return folder


def write_frames(folder: Path, size: int = 32, *, mask_size: int | None = None) -> Path:
    """A frames folder (``frames.json`` + PNGs, the :func:`codesign.data.frames.save_frames` format).

    One train and one held-out frame with the can 0.3 m in front of the camera; ``mask_size`` rewrites the
    held-out frame's mask at another size (a defect the loader must name).
    """
    import torch

    from codesign.data.frames import save_frames
    from codesign.data.types import Frame, FrameSet
    from codesign.geometry.camera import Intrinsics

    K = Intrinsics.from_fov(np.deg2rad(50.0), size, size)
    obj2cam = torch.eye(4)
    obj2cam[2, 3] = -0.3
    mask = torch.zeros(size, size)
    mask[size // 4 : 3 * size // 4, size // 3 : 2 * size // 3] = 1.0
    bg = torch.rand(size, size, 3, generator=torch.Generator().manual_seed(0))
    fs = FrameSet(train=[Frame(background=bg, K=K, obj2cam=obj2cam, mask=mask, image=None, name="t0")],
                  heldout=[Frame(background=bg.flip(0), K=K, obj2cam=obj2cam, mask=mask, image=None, name="h0")])
    out = save_frames(fs, folder)
    if mask_size is not None:
        entry = next(e for e in json.loads(out.read_text())["frames"] if e["split"] == "heldout")
        _png(folder / entry["mask"], np.zeros((mask_size, mask_size), np.uint8))
    return folder


def write_mesh_without_uv(folder: Path, name: str = "box.obj") -> Path:
    """An OBJ of a 5 cm box with no UV coordinates and no texture."""
    import trimesh

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    trimesh.creation.box(extents=(0.05, 0.05, 0.05)).export(path)
    return path


def onnx_identity_model(input_shape: list[int]):
    """A one-node ONNX graph declaring input ``input_shape``: ``Y = ReduceMean(X, axis 1, keepdims)``."""
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("X", TensorProto.FLOAT, input_shape)
    y = helper.make_tensor_value_info("Y", TensorProto.FLOAT, [input_shape[0], 1, *input_shape[2:]])
    axes = helper.make_tensor("axes", TensorProto.INT64, [1], [1])
    nodes = [helper.make_node("ReduceMean", ["X", "axes"], ["Y"], keepdims=1)]
    graph = helper.make_graph(nodes, "mean_channels", [x], [y], initializer=[axes])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def onnx_nan_model(size: int = 32):
    """An ONNX graph whose output is NaN everywhere: ``Y = (X - X) / (X - X)`` (0 / 0)."""
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("X", TensorProto.FLOAT, [1, 3, size, size])
    y = helper.make_tensor_value_info("Y", TensorProto.FLOAT, [1, 3, size, size])
    nodes = [helper.make_node("Sub", ["X", "X"], ["Z"]), helper.make_node("Div", ["Z", "Z"], ["Y"])]
    graph = helper.make_graph(nodes, "nan_out", [x], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def write_onnx(path: Path, model=None, garbage: bool = False) -> Path:
    """Write an ONNX model (or 4 kB of random bytes with ``garbage``) to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if garbage:
        path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    else:
        import onnx

        onnx.save(model, str(path))
    return path


def write_card(folder: Path, *, model: str = "model.onnx", size: tuple[int, int] = (32, 32),
               extra: str = "", input_extra: str = "", name: str = "card.toml") -> Path:
    """An estimator card for an ONNX segmentation net; ``extra``/``input_extra`` append raw TOML lines."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(
        "[estimator]\n"
        f'kind = "onnx"\npath = "{model}"\ntask = "segmentation"\n{extra}\n'
        "[input]\n"
        f"size = [{size[0]}, {size[1]}]\n{input_extra}\n"
        "[output]\nindex = 0\nactivation = \"sigmoid\"\nchannel = 0\n"
    )
    return path


def codesign_subprocess(args: list[str], cwd: Path, timeout: float = 300, **popen: Any):
    """Run ``python -m codesign.cli ARGS`` (the console entry point) in a fresh interpreter; ``background=True``:
    a ``Popen`` (its stdout and stderr piped unless ``stdout``/``stderr`` say otherwise, e.g. a file)."""
    env = dict(os.environ, PYOPENGL_PLATFORM="egl", PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "codesign.cli", *args]
    if popen.pop("background", False):
        popen.setdefault("stdout", subprocess.PIPE)
        popen.setdefault("stderr", subprocess.PIPE)
        return subprocess.Popen(cmd, cwd=cwd, env=env, **popen)
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, **popen)


def cached_base_checkpoint(tmp_path_factory, density_bias: float = 5.0) -> Path:
    """:func:`base_checkpoint` written once per test session (the file is ~60 MB: the grid's hash table)."""
    path = tmp_path_factory.getbasetemp() / f"base_bias{density_bias:g}.pt"
    if not path.exists():
        base_checkpoint(path, density_bias)
    return path
