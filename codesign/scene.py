"""Scene loading, the first step of every command: scene file → config → mesh → views and frames.

* :func:`load_scene` reads and validates a scene file (with the command line's overrides) and loads the mesh:
  a :class:`Scene`; :func:`resolved_tables` is the config a run writes to ``config.toml``.
* :func:`scene_views` synthesises the object's training and held-out views (``[views]``);
  :func:`views_matching_frames` enlarges them when the frames see the object more finely (``views.match_frames``).
* :func:`build_frames` makes (or loads) the scene frames (``[frames]``), with the target region
  (:func:`target_region`, ``frames.target_mask``) attached.
* :func:`load_scene_estimator` loads the frozen estimator of the scene's card.
* :func:`source_dataset`: what ``codesign train`` trains on (a scene file, a transforms.json or an LLFF folder).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from codesign.config import Config, config_to_dict, load_config, resolve_path
from codesign.data.types import Frame, FrameSet, ViewDataset
from codesign.errors import InputError
from codesign.progress import say

__all__ = [
    "Scene",
    "load_scene",
    "resolved_tables",
    "scene_views",
    "build_frames",
    "views_matching_frames",
    "target_region",
    "load_scene_estimator",
    "source_dataset",
]


@dataclass
class Scene:
    """A loaded scene: its config, the textured mesh and the object's box."""

    cfg: Config
    mesh: Any  # trimesh.Trimesh
    aabb: Tensor
    mesh_path: str
    card_path: Path | None


def load_scene(scene: str | Path, overrides: dict | None = None, cli_paths: dict | None = None, *,
               need_estimator: bool = True) -> Scene:
    """Read a scene file, apply CLI overrides and load the mesh (paths: see :mod:`codesign.config`).

    Everything is validated here, before any output is written; ``need_estimator=False`` (``codesign train``,
    ``synth``) skips resolving the estimator card.
    """
    from codesign.data.procedural import load_mesh, mesh_aabb

    cli_paths = cli_paths or {}
    ov = {k: dict(v) for k, v in (overrides or {}).items()}
    if "mesh" in cli_paths:
        ov.setdefault("object", {})["mesh"] = cli_paths["mesh"]
    if "estimator" in cli_paths:
        ov.setdefault("estimator", {})["card"] = cli_paths["estimator"]
    cfg = load_config(scene, ov)
    base = cfg.base_dir
    spec = cfg.object.mesh
    if spec.startswith("procedural:"):
        mesh_path = spec
    else:
        mesh_path = str(resolve_path(spec, base, what="mesh", from_cli="mesh" in cli_paths))
    card = (resolve_path(cfg.estimator.card, base, what="estimator card", from_cli="estimator" in cli_paths)
            if need_estimator else None)
    try:
        mesh = load_mesh(mesh_path)
    except (FileNotFoundError, ValueError) as exc:
        raise InputError(str(exc)) from None
    return Scene(cfg=cfg, mesh=mesh, aabb=mesh_aabb(mesh), mesh_path=mesh_path, card_path=card)


def resolved_tables(scene: Scene) -> dict:
    """The config as written to ``config.toml``: paths resolved so the run can be repeated from anywhere."""
    tables = config_to_dict(scene.cfg)
    prefixed = lambda s: s.split(":", 1)[0] in ("procedural", "zoo", "shared")  # noqa: E731
    if not prefixed(scene.cfg.object.mesh):
        tables["object"]["mesh"] = scene.mesh_path
    if not prefixed(scene.cfg.estimator.card) and scene.card_path is not None:
        tables["estimator"]["card"] = str(scene.card_path)
    return tables


def scene_views(scene: Scene, *, progress: bool = False) -> ViewDataset:
    """The scene's synthesised training + held-out views of the object (``[views]`` of the scene file);
    ``progress``: a bar on stderr."""
    from codesign.data.synth import ViewCameras, render_views

    v = scene.cfg.views
    cameras = ViewCameras(count=v.count, resolution=v.resolution, fov_deg=v.fov_deg, distance=v.distance,
                          layout=v.layout, seed=scene.cfg.scene.seed)
    return render_views(scene.mesh, cameras=cameras, supersample=v.supersample, progress=progress)


def build_frames(scene: Scene) -> FrameSet:
    """Scene frames: synthesised from the mesh on background photos, or loaded from ``frames.path``; with
    ``frames.target_mask`` each frame's ``target`` is that texture region at the frame's pose."""
    from codesign.data.frames import FrameCameras, load_frames, make_frames

    f = scene.cfg.frames
    if f.path:
        fs = load_frames(resolve_path(f.path, scene.cfg.base_dir, what="frames folder"))
    else:
        cameras = FrameCameras(resolution=f.resolution, fov_deg=f.fov_deg, distance=f.distance,
                               max_tilt_deg=f.max_tilt_deg, yaw_deg=f.yaw_deg)
        fs = make_frames(scene.mesh, train_backgrounds=list(f.train_backgrounds),
                         heldout_backgrounds=list(f.heldout_backgrounds), per_background=f.per_background,
                         cameras=cameras, seed=scene.cfg.scene.seed, base_dir=scene.cfg.base_dir)
    region = target_region(scene)
    if region is not None:
        fs = replace(fs, train=region.attach(fs.train), heldout=region.attach(fs.heldout))
    return fs


def views_matching_frames(scene: Scene, frames: list[Frame], quiet: bool = False) -> tuple[Scene, float]:
    """The scene with its training views enlarged, when ``views.match_frames`` and the frames resolve the
    object more finely than the views would; and the ratio (frames' sharpest pixels per metre at the object
    over the views'). Views are made square-pixel at ``views.distance``; frames at their object's depth."""
    v = scene.cfg.views
    view_fx = v.resolution[0] / (2.0 * math.tan(math.radians(v.fov_deg) / 2.0))
    view_ppm = view_fx / v.distance
    depths = [(f.K.fx, float(-f.obj2cam[2, 3])) for f in frames]
    frame_ppm = max((fx / z for fx, z in depths if z > 0), default=0.0)
    ratio = frame_ppm / view_ppm
    if not v.match_frames or ratio <= 1.0:
        return scene, ratio
    res = tuple(int(math.ceil(r * ratio / 8.0) * 8) for r in v.resolution)
    say(quiet, f"views enlarged to {res[0]}x{res[1]}: the frames see the object {ratio:.2f}x sharper than "
               f"{v.resolution[0]}x{v.resolution[1]} views would (views.match_frames)")
    return replace(scene, cfg=replace(scene.cfg, views=replace(v, resolution=res))), ratio


_REGIONS: dict = {}


def target_region(scene: Scene):
    """The scene's :class:`~codesign.data.frames.TextureRegion` (``frames.target_mask``), or None.

    ``frames.target_mask`` is a UV-space mask image, or ``text:N``: the N largest words the scene's text detector
    finds on the mesh's texture (:mod:`codesign.data.text_target`; made once per process and scene).
    """
    spec = scene.cfg.frames.target_mask
    if not spec:
        return None
    key = (spec, str(scene.mesh_path), str(scene.card_path), str(scene.cfg.base_dir))
    if key in _REGIONS:
        return _REGIONS[key]
    from PIL import Image, UnidentifiedImageError

    from codesign.data.frames import TextureRegion

    if spec.startswith("text:"):
        try:
            words = int(spec.split(":", 1)[1])
            assert words >= 1
        except (ValueError, AssertionError):
            raise InputError(f"frames.target_mask = {spec!r}: use text:N with N >= 1 (the N largest words)") from None
        from codesign.data.procedural import mesh_texture
        from codesign.data.text_target import text_target_mask

        try:
            image, _ = text_target_mask(mesh_texture(scene.mesh), load_scene_estimator(scene), words=words)
        except ValueError as e:
            raise InputError(f"frames.target_mask = {spec!r}: {e}") from None
        name = spec
    else:
        path = resolve_path(spec, scene.cfg.base_dir, what="frames.target_mask image")
        if not path.is_file():
            raise InputError(f"frames.target_mask = {spec!r}: file not found at {path}")
        try:
            image = Image.open(path)
            image.load()
        except (UnidentifiedImageError, OSError) as e:
            raise InputError(f"frames.target_mask = {spec!r}: not a readable image ({e})") from None
        name = str(path)
    try:
        region = TextureRegion(scene.mesh, image, name=name)
    except ValueError as e:
        raise InputError(f"frames.target_mask: {e}") from None
    _REGIONS[key] = region
    return region


def load_scene_estimator(scene: Scene):
    """The frozen estimator of the scene's card (:func:`codesign.adapters.registry.load_estimator`)."""
    from codesign.adapters.registry import load_estimator

    return load_estimator(scene.card_path, force=scene.cfg.estimator.force)


REAL_CAPTURE_HELDOUT_EVERY = 8
"""Hold-out of a dataset without this project's own split: every 8th view, ``i % 8 == 0`` (NeRF's ``llffhold``,
the LLFF / mip-NeRF 360 protocol), unless ``views.heldout_every`` is set."""


def source_dataset(source: Path, scene_overrides: dict | None, cli_paths: dict | None,
                   quiet: bool) -> tuple[Scene, ViewDataset | None]:
    """``codesign train``'s input: a scene file (its views are synthesised later: the dataset is None), a
    transforms.json (or its folder), or an LLFF folder (a scene without a mesh, the config from the overrides).

    A dataset is loaded at ``train.downscale`` (images and intrinsics reduced by that integer factor, area
    filter; 0: 1 for a transforms.json, NeRF's 8 for an LLFF folder), held out every 8th view
    (:data:`REAL_CAPTURE_HELDOUT_EVERY`) unless ``views.heldout_every`` is given, and put in the scene box of
    :func:`codesign.data.bounds.resolve_scene_box` (``aabb``, ``aabb_source``; cameras that look away from it:
    an :class:`InputError`).
    """
    from codesign.config import config_from_dict
    from codesign.data.bounds import resolve_scene_box

    source = Path(source)
    if source.suffix == ".toml":
        scene = load_scene(source, scene_overrides, cli_paths, need_estimator=False)
        if scene.cfg.train.downscale > 1:
            raise InputError(f"train.downscale = {scene.cfg.train.downscale} (--downscale) applies to datasets; {source} "
                             f"is a scene file: set views.resolution instead")
        return scene, None
    ov = {k: dict(v) for k, v in (scene_overrides or {}).items()}
    ov.setdefault("views", {}).setdefault("heldout_every", REAL_CAPTURE_HELDOUT_EVERY)
    cfg = config_from_dict(ov, source="")
    factor = cfg.train.downscale
    if source.is_dir() and (source / "poses_bounds.npy").exists():
        from codesign.data.llff import load_llff

        ds = load_llff(source, factor=factor or 8, split="all")
    elif source.name.endswith(".json") or (source.is_dir() and (source / "transforms.json").exists()):
        from codesign.data.blender import load_transforms

        ds = load_transforms(source if source.suffix == ".json" else source / "transforms.json", downscale=factor or 1)
    else:
        raise InputError(f"{source}: not a scene file (.toml), a transforms.json dataset or an LLFF folder (poses_bounds.npy)")
    box = resolve_scene_box(ds, source)
    ds = replace(ds, aabb=box.aabb, aabb_source=box.source)  # run_train says it, once the input is valid
    return Scene(cfg=cfg, mesh=None, aabb=box.aabb, mesh_path="", card_path=Path()), ds
