"""Mitsuba 3 scenes of a textured mesh seen by one of our cameras, under named lights; the only Mitsuba importer.

``mitsuba`` and ``drjit`` are imported lazily (extra ``codesign[mitsuba]``), and :func:`mitsuba_module` is the one
place that calls ``mi.set_variant``.  The variant is ``llvm_ad_rgb`` (vectorised, differentiable) when Dr.Jit
finds LLVM >= 19, else ``scalar_rgb`` with a warning: with an older LLVM (Debian 12's LLVM 15) the first
LLVM render aborts the whole process without a Python exception, so the version is checked before any render.

Conventions:

* **Camera.** Our cameras are OpenGL (x right, y up, looking down -z); Mitsuba's ``perspective`` sensor looks
  down its local +z with local +x to the image's *left* and +y up.  The scene is built in our camera frame
  (the world is the OpenGL camera), so the sensor's ``to_world`` is ``diag(-1, 1, -1)`` (a half turn about y)
  and the mesh's vertices are moved by ``obj2cam``.  ``fov_axis="x"`` with ``fov = 2 atan(W / 2 fx)``, and
  the principal point goes in as ``principal_point_offset_x = (W/2 - cx) / W``, ``..._y = (H/2 - cy) / H``
  (Mitsuba's offsets are fractions of the film, positive moving the image centre left/up).  Mitsuba's pinhole
  has square pixels, so for ``fy != fx`` the scene's camera-space y is scaled by ``fy / fx`` (normals by the
  inverse transpose): the projection is exact, shading sees a slightly stretched object.  Lens distortion
  is refused (undistort the photo first).  ``tests/test_crosscheck.py`` checks that points land on the pixel
  that :func:`codesign.geometry.camera.project_points` gives, within 0.5 px.
* **UVs.** trimesh/OpenGL UVs have ``v = 0`` at the image's bottom row; Mitsuba's bitmap lookup has ``v = 0`` at
  the top row, so ``v -> 1 - v``.  Vertices are taken as they are (load meshes with ``process=False``: UV
  seams are duplicated vertices), so seams are kept.
* **Colour.** The texture is sRGB-encoded; it becomes a float32 ``bitmap`` with the sRGB flag and
  ``raw=False``, which Mitsuba linearises once at load.  Renders are linear radiance; :func:`render`
  un-premultiplies by the film's alpha, clips to [0, 1] (a camera saturates) and encodes sRGB, so its output is
  what the estimator sees.  The BSDF is a two-sided ``diffuse`` (albedo = linear texture).  Texture filtering
  and pixel integration happen in linear light (physically right: each pixel converges to the texture's
  average over its footprint).  pyrender's plain flat render does not: GL builds its mip-maps from the sRGB
  texels, picks the level isotropically from the larger footprint axis (overblurring surfaces seen at a slant,
  e.g. a can's sides) and resolves MSAA in sRGB.  On the default scene's 8 held-out frames (128 px, can
  25-45 px tall) Mitsuba at 256 spp is 22.2 dB (object PSNR) from that render but 34.2 dB from pyrender's
  own 8x supersample averaged in linear light (``render_mesh(..., supersample=8)``), and the plain render is
  23.4 dB from that supersample: the gap is the plain render's texture filtering, not this scene (camera,
  UVs, colour, light scale).  spp noise is 0.2 dB of it (16 vs 256 spp), the silhouette < 1 dB.
* **Alpha.** The film is RGBA with a box filter (pixel coverage) and the emitters are hidden from camera rays,
  so ``alpha`` is the fraction of a pixel's samples that hit the object and ``rgb`` is 0 where it is 0.

Lights (all placed in the camera frame relative to the object: ``c`` is the object's box centre in camera
coordinates, ``D = |c|`` the camera-object distance, and a light "at direction ``w``" sits at ``c + D w/|w|``,
``w`` in OpenGL camera axes, +z pointing back toward the camera):

* ``"uniform"`` -- constant environment of radiance 1, nothing else: the **training light**.  On a convex
  object a diffuse albedo ``a`` then reflects exactly ``a`` (the cosine-weighted hemisphere integrates to
  1), so the sRGB render equals the texture, i.e. pyrender's flat (unlit) render.
* ``"dim"`` -- the same environment at radiance 0.3 (an under-exposed photo).
* ``"key_warm"`` -- one point light at ``w = (-0.55, 0.6, 0.6)`` (upper left, on the camera's side), colour of a
  3200 K black body (scaled so its brightest channel is 1), intensity ``0.9 pi D^2`` so a surface facing it at
  distance ``D`` reflects 0.9 x albedo x colour; plus an environment of radiance 0.12.  Hard shadows.
* ``"two_lights_cool"`` -- point lights at ``w = (0.7, 0.35, 0.6)`` (6500 K, weight 0.6) and
  ``w = (-0.6, -0.45, 0.5)`` (9000 K, weight 0.45), intensity ``weight pi D^2``, plus environment 0.06.

The environment-only lights use the ``direct`` integrator with BSDF sampling only (nearly noise-free for a
constant environment); the point lights use ``direct`` with one emitter sample per emitter and one BSDF sample
per spp, combined by MIS.
``direct`` ignores inter-reflection (exact for convex objects); ``integrator="path"`` adds it.

Example:
    >>> from codesign.data.procedural import make_can
    >>> K = Intrinsics(fx=80.0, fy=80.0, cx=32.0, cy=32.0, width=64, height=64)
    >>> pose = torch.eye(4); pose[2, 3] = -0.4
    >>> rgb, alpha = render(mitsuba_scene(make_can(), None, K, pose, light="uniform", spp=8))  # doctest: +SKIP
    >>> tuple(rgb.shape), tuple(alpha.shape)  # doctest: +SKIP
    ((64, 64, 3), (64, 64))
"""

from __future__ import annotations

import math
import warnings
from functools import lru_cache
from typing import Any, Literal, assert_never, get_args

import numpy as np
import torch
import trimesh
from PIL import Image
from torch import Tensor

from codesign.colour import blackbody_rgb

from codesign.data.procedural import mesh_texture
from codesign.colour import linear_to_srgb
from codesign.geometry.camera import Intrinsics

__all__ = [
    "LightName",
    "LIGHTS",
    "MITSUBA_EXTRA_HINT",
    "select_variant",
    "mitsuba_module",
    "available_variant",
    "has_ad_variant",
    "blackbody_rgb",
    "texture_array",
    "mesh_texture",
    "mitsuba_scene",
    "render",
    "render_linear",
    "texture_param_key",
]

LightName = Literal["uniform", "dim", "key_warm", "two_lights_cool"]
LIGHTS: tuple[str, ...] = get_args(LightName)
"""Every named lighting condition (see the module docs)."""

MITSUBA_EXTRA_HINT = "install the extra: pip install 'codesign[mitsuba]' (mitsuba==3.9.1, drjit==1.5.0)"

MIN_LLVM = (19,)
"""Oldest LLVM with which Mitsuba's LLVM variants render without aborting the process."""

_WARM_K, _COOL_K, _COLD_K = 3200.0, 6500.0, 9000.0


# ----------------------------------------------------------------------------------------------------- variant


def select_variant(llvm_version: tuple[int, ...] | None) -> str:
    """``"llvm_ad_rgb"`` when ``llvm_version >= (19,)``, else ``"scalar_rgb"`` (pure: no import, no side effect)."""
    if llvm_version is not None and len(llvm_version) > 0 and tuple(int(v) for v in llvm_version) >= MIN_LLVM:
        return "llvm_ad_rgb"
    return "scalar_rgb"


def _llvm_version(dr: Any) -> tuple[int, ...] | None:
    """The LLVM that Dr.Jit loaded, or None when it found none."""
    try:
        v = dr.detail.llvm_version()
    except Exception:  # drjit raises when libLLVM cannot be loaded at all
        return None
    if v is None:
        return None
    v = tuple(int(x) for x in v)
    return v if v and v[0] > 0 else None


@lru_cache(maxsize=1)
def mitsuba_module() -> tuple[Any, Any]:
    """``(mitsuba, drjit)`` with the variant set once per process (see the module docs); ImportError names the extra."""
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as e:
        raise ImportError(f"codesign.crosscheck needs Mitsuba 3 and Dr.Jit ({e}); {MITSUBA_EXTRA_HINT}") from e
    version = _llvm_version(dr)
    variant = select_variant(version)
    if variant == "scalar_rgb":
        warnings.warn(
            f"Dr.Jit found LLVM {version or 'none'} (< {MIN_LLVM[0]}): Mitsuba's LLVM variant would abort the process, "
            "so renders use the slow, non-differentiable scalar_rgb variant; install libllvm19 (Debian: "
            "apt-get install libllvm19) for llvm_ad_rgb",
            RuntimeWarning,
            stacklevel=2,
        )
    if mi.variant() != variant:
        mi.set_variant(variant)
    return mi, dr


def available_variant() -> str:
    """The Mitsuba variant renders use in this process (sets it on first call); ImportError names the extra."""
    mi, _ = mitsuba_module()
    return str(mi.variant())


def has_ad_variant() -> bool:
    """Whether the differentiable ``llvm_ad_rgb`` variant is in use (False also when Mitsuba is missing)."""
    try:
        mi, _ = mitsuba_module()
    except ImportError:
        return False
    return mi.variant() == "llvm_ad_rgb"


# ------------------------------------------------------------------------------------------------------ colour


# blackbody_rgb lives in codesign.colour (pure numpy, shared with the lighting EOT); re-exported here.


# ----------------------------------------------------------------------------------------------------- inputs


def texture_array(texture: Image.Image | np.ndarray | Tensor, *, max_size: int | None = None) -> np.ndarray:
    """Any sRGB texture (PIL image, uint8 or float [0, 1] array/tensor (H, W, 3|4)) -> float32 (H, W, 3) sRGB.

    ``max_size`` downsamples (area filter) so the longer edge is at most that many texels.
    """
    if isinstance(texture, Image.Image):
        img = texture.convert("RGB")
        if max_size is not None and max(img.size) > max_size:
            s = max_size / max(img.size)
            img = img.resize((max(1, round(img.size[0] * s)), max(1, round(img.size[1] * s))), Image.Resampling.BOX)
        return np.asarray(img, dtype=np.float32) / 255.0
    arr = texture.detach().cpu().numpy() if isinstance(texture, Tensor) else np.asarray(texture)
    if arr.ndim != 3 or arr.shape[-1] not in (3, 4):
        raise ValueError(f"texture must be (H, W, 3|4), got shape {arr.shape}")
    arr = arr[..., :3]
    if arr.dtype == np.uint8:
        arr = arr.astype(np.float32) / 255.0
    elif np.issubdtype(arr.dtype, np.floating):
        if not np.isfinite(arr).all() or arr.min() < 0.0 or arr.max() > 1.0:
            raise ValueError("float texture must be finite sRGB values in [0, 1]")
        arr = arr.astype(np.float32)
    else:
        raise ValueError(f"texture dtype {arr.dtype} not supported: use uint8 or float in [0, 1]")
    if max_size is not None and max(arr.shape[:2]) > max_size:
        return texture_array(Image.fromarray(np.round(arr * 255.0).astype(np.uint8)), max_size=max_size)
    return np.ascontiguousarray(arr)


def _use_vertex_normals(mesh: trimesh.Trimesh, max_angle_deg: float = 35.0) -> bool:
    """Smooth shading only where it is right: every vertex normal within ``max_angle_deg`` of its faces' normals.

    A box (shared corner vertices) fails and is shaded flat; a UV-split cylinder (separate cap vertices) passes.
    """
    faces = np.asarray(mesh.faces)
    keep = np.asarray(mesh.area_faces) > 0.0
    if not keep.any():
        return False
    fn = np.asarray(mesh.face_normals)[keep]
    vn = np.asarray(mesh.vertex_normals)[faces[keep]]
    cos = np.einsum("fk,fck->fc", fn, vn)
    return bool(cos.min() > math.cos(math.radians(max_angle_deg)))


def _mi_mesh(mi: Any, mesh: trimesh.Trimesh, obj2cam: np.ndarray, y_scale: float, bsdf: Any) -> Any:
    """The mesh moved into the (y-scaled) OpenGL camera frame as an ``mi.Mesh`` with UVs and the given BSDF."""
    uv = getattr(mesh.visual, "uv", None)
    if uv is None or len(uv) != len(mesh.vertices):
        raise ValueError("mesh needs one UV per vertex (mesh.visual.uv); load it with trimesh.load(path, process=False)")
    S = np.diag([1.0, y_scale, 1.0])
    R, t = obj2cam[:3, :3], obj2cam[:3, 3]
    V = (np.asarray(mesh.vertices, np.float64) @ R.T + t) @ S.T
    F = np.asarray(mesh.faces, np.int64)
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ValueError(f"mesh must be a non-empty triangle mesh, got faces of shape {F.shape}")
    UV = np.asarray(uv, np.float64).copy()
    UV[:, 1] = 1.0 - UV[:, 1]
    smooth = _use_vertex_normals(mesh)
    props = mi.Properties()
    props["bsdf"] = bsdf
    m = mi.Mesh("object", len(V), len(F), props=props, has_vertex_normals=smooth, has_vertex_texcoords=True)
    params = mi.traverse(m)
    # The buffers' own array types (mi.Float in the JIT variants, dr.scalar.ArrayXf in scalar_rgb).
    floats, ints = type(params["vertex_positions"]), type(params["faces"])
    params["vertex_positions"] = floats(V.astype(np.float32).ravel())
    params["faces"] = ints(F.astype(np.uint32).ravel())
    params["vertex_texcoords"] = floats(UV.astype(np.float32).ravel())
    if smooth:
        N = np.asarray(mesh.vertex_normals, np.float64) @ R.T @ np.linalg.inv(S)
        N /= np.linalg.norm(N, axis=-1, keepdims=True).clip(min=1e-12)  # zero normals stay zero, no NaN
        params["vertex_normals"] = floats(N.astype(np.float32).ravel())
    params.update()
    return m


def _lights(light: str, centre: np.ndarray, y_scale: float) -> dict[str, dict]:
    """Emitter dicts for a named light (camera-frame positions, see the module docs)."""
    D = float(np.linalg.norm(centre))

    def env(radiance: float) -> dict:
        return {"type": "constant", "radiance": {"type": "rgb", "value": [radiance] * 3}}

    def point(w: tuple[float, float, float], kelvin: float, weight: float) -> dict:
        w_ = np.asarray(w, np.float64) / np.linalg.norm(w)
        pos = (centre + D * w_) * np.array([1.0, y_scale, 1.0])
        rgb = np.asarray(blackbody_rgb(kelvin))
        colour = rgb / rgb.max() * weight * math.pi * D * D
        return {"type": "point", "position": pos.tolist(), "intensity": {"type": "rgb", "value": colour.tolist()}}

    match light:
        case "uniform":
            return {"env": env(1.0)}
        case "dim":
            return {"env": env(0.3)}
        case "key_warm":
            return {"env": env(0.12), "key": point((-0.55, 0.6, 0.6), _WARM_K, 0.9)}
        case "two_lights_cool":
            return {
                "env": env(0.06),
                "key": point((0.7, 0.35, 0.6), _COOL_K, 0.6),
                "fill": point((-0.6, -0.45, 0.5), _COLD_K, 0.45),
            }
        case _:
            raise ValueError(f"unknown light {light!r}; choose one of {LIGHTS}")


_MAX_DEPTH = 4
"""Path length of the ``path`` and ``prb`` integrators (2 would be direct light only)."""


def _integrator(light: str, integrator: Literal["direct", "path", "prb"], max_depth: int, n_emitters: int) -> dict:
    env_only = light in ("uniform", "dim")
    match integrator:
        case "direct":
            d = {"type": "direct", "hide_emitters": True}
            if env_only:
                # A constant environment seen by a cosine-sampled diffuse BSDF has weight = albedo: no noise.
                d.update(emitter_samples=0, bsdf_samples=1)
            else:
                # One emitter sample per emitter (each picks an emitter at random): rarely-picked point lights
                # would otherwise dominate the noise.
                d.update(emitter_samples=int(n_emitters), bsdf_samples=1)
            return d
        case "path":
            return {"type": "path", "hide_emitters": True, "max_depth": int(max_depth)}
        case "prb":
            return {"type": "prb", "hide_emitters": True, "max_depth": int(max_depth)}
        case _:
            assert_never(integrator)


def mitsuba_scene(
    mesh: trimesh.Trimesh,
    texture: Image.Image | np.ndarray | Tensor | None,
    K: Intrinsics,
    obj2cam: Tensor | np.ndarray,
    *,
    light: str = "uniform",
    spp: int = 16,
    integrator: Literal["direct", "path", "prb"] = "direct",
    max_texture_size: int | None = 2048,
) -> dict:
    """Mitsuba dict scene of ``mesh`` with ``texture`` seen by camera ``K`` at object-to-camera pose ``obj2cam``.

    Args:
        mesh: triangle mesh with per-vertex UVs (``mesh.visual.uv``), object frame, metres.
        texture: sRGB texture (PIL / (H, W, 3|4) uint8 or float [0, 1]); None uses the mesh's own image.
        K: pinhole intrinsics (no distortion).
        obj2cam: (4, 4) object-to-camera pose, OpenGL camera axes.
        light: one of :data:`LIGHTS`.
        spp: samples per pixel (the sampler's count; :func:`render` may override it).
        integrator: ``"direct"`` (default), ``"path"`` (inter-reflections, paths of up to
            :data:`_MAX_DEPTH` segments), ``"prb"`` (differentiable, as long).
        max_texture_size: longest texture edge handed to Mitsuba (larger ones are area-downsampled).

    The film's reconstruction filter is a box (alpha is the pixel's coverage), the sampler Mitsuba's
    ``independent`` one with ``spp`` samples.

    Returns:
        A dict for ``mi.load_dict`` (its ``"object"`` entry is a ready ``mi.Mesh``).
    """
    mi, _ = mitsuba_module()
    if not isinstance(K, Intrinsics):
        raise ValueError(f"K must be an Intrinsics, got {type(K).__name__}")
    if K.has_distortion:
        raise ValueError("Mitsuba's perspective sensor is an ideal pinhole; K has lens distortion (undistort the photo first)")
    if K.width < 1 or K.height < 1 or not (K.fx > 0 and K.fy > 0):
        raise ValueError(f"K must have a positive size and focal lengths, got {K}")
    if int(spp) < 1:
        raise ValueError(f"spp={spp} must be >= 1")
    if light not in LIGHTS:
        raise ValueError(f"unknown light {light!r}; choose one of {LIGHTS}")
    T = (obj2cam.detach().cpu().double().numpy() if isinstance(obj2cam, Tensor) else np.asarray(obj2cam, np.float64))
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"obj2cam must be a finite (4, 4) pose, got shape {T.shape}")
    tex = texture_array(mesh_texture(mesh) if texture is None else texture, max_size=max_texture_size)

    bitmap = mi.Bitmap(tex)
    bitmap.set_srgb_gamma(True)
    bsdf = mi.load_dict(
        {
            "type": "twosided",
            "material": {
                "type": "diffuse",
                "reflectance": {"type": "bitmap", "bitmap": bitmap, "raw": False, "wrap_mode": "clamp", "filter_type": "bilinear"},
            },
        }
    )
    y_scale = K.fy / K.fx
    obj = _mi_mesh(mi, mesh, T, y_scale, bsdf)

    bounds = np.asarray(mesh.bounds, np.float64)
    centre = T[:3, :3] @ bounds.mean(0) + T[:3, 3]
    if centre[2] >= 0.0:
        raise ValueError(f"the object's centre is behind the camera (camera z = {centre[2]:.3g} m; OpenGL looks down -z)")
    radius = 0.5 * float(np.linalg.norm(bounds[1] - bounds[0]))
    near = max(min(1e-2, 0.5 * (-centre[2] - radius)), 1e-4)
    far = max(1e4, 10.0 * (-centre[2] + radius))

    pixel_filter = {"type": "box"}
    sensor = {
        "type": "perspective",
        "fov_axis": "x",
        "fov": math.degrees(2.0 * math.atan(0.5 * K.width / K.fx)),
        "principal_point_offset_x": (0.5 * K.width - K.cx) / K.width,
        "principal_point_offset_y": (0.5 * K.height - K.cy) / K.height,
        "near_clip": near,
        "far_clip": far,
        "to_world": mi.ScalarTransform4f([[-1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, -1.0, 0], [0, 0, 0, 1.0]]),
        "film": {"type": "hdrfilm", "width": int(K.width), "height": int(K.height), "pixel_format": "rgba", "rfilter": pixel_filter},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }
    emitters = _lights(light, centre, y_scale)
    scene = {"type": "scene", "integrator": _integrator(light, integrator, _MAX_DEPTH, len(emitters)), "sensor": sensor, "object": obj}
    scene.update(emitters)
    return scene


def texture_param_key(params: Any) -> str:
    """Name of the object's texture data in ``mi.traverse(scene)`` (linear RGB, (H, W, 3) TensorXf)."""
    keys = [k for k in params.keys() if k.startswith("object.") and k.endswith("reflectance.data")]
    if len(keys) != 1:
        raise ValueError(f"expected one object texture parameter, found {keys}")
    return keys[0]


# ----------------------------------------------------------------------------------------------------- render


def render_linear(scene: dict | Any, spp: int | None = None, seed: int = 0) -> np.ndarray:
    """Raw Mitsuba film (H, W, 4) float32: premultiplied linear RGB and alpha.  No gradient."""
    mi, _ = mitsuba_module()
    loaded = mi.load_dict(scene) if isinstance(scene, dict) else scene
    img = mi.render(loaded, spp=0 if spp is None else int(spp), seed=int(seed))
    out = np.array(img, dtype=np.float32)
    if out.ndim != 3 or out.shape[-1] != 4:
        raise RuntimeError(f"expected an RGBA film, Mitsuba returned shape {out.shape}")
    return out


def render(scene: dict | Any, spp: int | None = None, seed: int = 0) -> tuple[Tensor, Tensor]:
    """Render a scene from :func:`mitsuba_scene`: (rgb (H, W, 3) float32 sRGB in [0, 1], alpha (H, W) float32).

    ``rgb`` is the object's own (un-premultiplied) colour, 0 where ``alpha`` is 0; composite it as
    ``rgb * alpha + background * (1 - alpha)``.  ``spp=None`` keeps the scene's sample count; the same
    ``seed`` gives the same image.  No gradient (see :mod:`codesign.crosscheck.texture_opt` for that).
    """
    film = torch.from_numpy(render_linear(scene, spp, seed))
    alpha = film[..., 3].clamp(0.0, 1.0)
    covered = alpha > 0.0
    # Un-premultiply; the clamp only keeps the untaken branch of the where finite.
    lin = torch.where(covered[..., None], film[..., :3] / alpha.clamp_min(1e-8)[..., None], torch.zeros_like(film[..., :3]))
    rgb = linear_to_srgb(lin.clamp(0.0, 1.0)) * covered[..., None]
    return rgb.to(torch.float32).contiguous(), alpha.to(torch.float32).contiguous()
