"""Textured mesh -> posed RGB, mask and depth views, rendered headless with pyrender (EGL).

Conventions:

* ``obj2cam`` is the object-to-camera pose in OpenGL camera axes (x right, y up, looking down -z), the same
  axes pyrender uses, so the pyrender camera node's pose is ``invert_pose(obj2cam)`` with the object at the
  origin of pyrender's world.
* Intrinsics are exact: ``pyrender.IntrinsicsCamera(fx, fy, cx, cy)`` maps a camera point to
  ``u = fx x / (-z) + cx``, ``v = cy - fy y / (-z)`` in window coordinates whose pixel centres are at +0.5,
  which is :func:`codesign.geometry.camera.project_points` (tested to 0.05 px).
* ``lighting="flat"`` renders the unlit texture colour (pyrender's FLAT shader: texture value x 1), i.e. the
  texture's sRGB value itself.  This is the "training light" that the Mitsuba cross-check reproduces with a
  constant environment and a diffuse BSDF.  ``"lit"`` adds a camera-aligned directional light and ambient light
  (pyrender's PBR shader, gamma 2.2 output) for variety.
* The colour pass uses pyrender's 4x MSAA and is un-premultiplied by the coverage, so inside the mask ``rgb`` is
  the object's own colour with no background fringe, and ``rgb * mask`` composites cleanly over any background.
  Mask and depth come from a second pass without multisampling, so they are sampled exactly at pixel centres
  (what a ray through ``(u + 0.5, v + 0.5)`` sees).  The mask is binary.
* Depth is z-depth in metres (distance along the viewing axis), 0 where the mask is 0.
* ``supersample=S`` (default 1: the behaviour above) renders the colour pass at S x the resolution and
  averages each pixel's S x S block in *linear* light, then encodes sRGB: the pixel's true area integral of
  the texture, which GL's mip-mapping (built from the sRGB texels, sampled isotropically, so overblurred
  where a surface is seen at a slant) and its sRGB-space MSAA resolve only approximate.  Measured on the
  default scene's 8 held-out frames: the default render is 23.4 dB from an 8x linear supersample, Mitsuba's
  physically based render (256 spp) 34.2 dB (``benchmarks/bench_mitsuba.py``).  The mask is then the pixel's
  *coverage* (the fraction of its S x S sample centres on the object, in [0, 1]) and ``rgb`` is premultiplied
  by it, so an edge pixel of the image is ``colour * coverage + background * (1 - coverage)``: what a camera
  (and Mitsuba's box filter) records.  Depth stays the pixel-centre sample (0 where the centre misses the
  object).
* :func:`normals_from_depth` turns a depth map into camera-space unit normals (for relighting a flat render,
  :func:`relight`: diffuse shading of the unlit texture colour under an ambient term and directional lights).

One OffscreenRenderer (one GL context) is kept per process and resized to each request's image size, so GL
objects never cross contexts; :func:`release_renderer` frees it (also called at exit).

Example:
    >>> from codesign.data.procedural import make_can
    >>> views = render_views(make_can(), cameras=ViewCameras(count=4, resolution=(32, 32)))  # doctest: +SKIP
    >>> tuple(views.images.shape)  # doctest: +SKIP
    (4, 32, 32, 3)
"""

from __future__ import annotations

import atexit
import hashlib
import math
import os
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, assert_never

import numpy as np
import torch
import trimesh
from torch import Tensor

from codesign.data.procedural import material_image, mesh_aabb, mesh_texture
from codesign.data.types import ViewDataset
from codesign.geometry.camera import Intrinsics, invert_pose
from codesign.progress import bar

__all__ = [
    "Lighting",
    "MeshRenderer",
    "render_mesh",
    "ViewCameras",
    "render_views",
    "synthesise_dataset",
    "look_at",
    "fibonacci_directions",
    "release_renderer",
    "offscreen_renderer",
    "import_pyrender",
    "DirectionalLight",
    "normals_from_depth",
    "relight",
]

Lighting = Literal["flat", "lit"]

_RENDERER: dict = {}  # the one OffscreenRenderer, under key "r"


def import_pyrender():
    """Import pyrender headless (EGL unless the user chose another PyOpenGL platform)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    # torch imports triton lazily (the first torch.optim optimiser imports torch._dynamo); triton's bundled LLVM
    # segfaults when it is loaded after Mesa's EGL/llvmpipe is in the process. Loading it first is safe.
    import torch._dynamo  # noqa: F401
    try:
        import pyrender
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("mesh rendering needs pyrender: pip install 'codesign[synth]'") from e
    return pyrender


def offscreen_renderer(width: int, height: int):
    """The shared OffscreenRenderer, resized to (width, height)."""
    pyrender = import_pyrender()
    r = _RENDERER.get("r")
    if r is None:
        r = pyrender.OffscreenRenderer(width, height)
        _RENDERER["r"] = r
    r.viewport_width, r.viewport_height = int(width), int(height)
    return r


def release_renderer() -> None:
    """Free the shared GL context and its buffers (a later render makes a new one)."""
    _LAST.clear()
    r = _RENDERER.pop("r", None)
    if r is not None:
        r.delete()


atexit.register(release_renderer)


def _texture_image(mesh: trimesh.Trimesh) -> np.ndarray:
    """The mesh's base-colour texture as (h, w, 3|4) uint8, or raise naming what is missing."""
    image = mesh_texture(mesh)
    arr = np.asarray(image.convert("RGBA") if image.mode not in ("RGB", "RGBA") else image)
    return np.ascontiguousarray(arr[..., :3])


class MeshRenderer:
    """A textured mesh prepared once (GL buffers, texture) and rendered from many poses.

    Args:
        mesh: triangle mesh with ``TextureVisuals`` (per-vertex UVs and a texture image).
        lighting: ``"flat"`` (unlit texture colour) or ``"lit"`` (directional + ambient light).
    """

    def __init__(self, mesh: trimesh.Trimesh, lighting: Lighting = "flat") -> None:
        pyrender = import_pyrender()
        self.lighting = lighting
        tex = pyrender.Texture(source=_texture_image(mesh), source_channels="RGB")
        material = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=[1.0, 1.0, 1.0, 1.0], baseColorTexture=tex, metallicFactor=0.0, roughnessFactor=1.0,
            doubleSided=True,
        )
        prim = pyrender.Primitive(
            positions=np.asarray(mesh.vertices, dtype=np.float32),
            normals=np.asarray(mesh.vertex_normals, dtype=np.float32),
            texcoord_0=np.asarray(mesh.visual.uv, dtype=np.float32),
            indices=np.asarray(mesh.faces, dtype=np.uint32),
            material=material,
        )
        match lighting:
            case "flat":
                ambient = (0.0, 0.0, 0.0)
            case "lit":
                ambient = (0.35, 0.35, 0.35)
            case _:
                assert_never(lighting)
        self.scene = pyrender.Scene(bg_color=(0.0, 0.0, 0.0, 0.0), ambient_light=ambient)
        self._mesh_node = self.scene.add(pyrender.Mesh([prim]))
        self.extent = float(np.max(mesh.extents))
        self.centre = np.asarray(mesh.bounds, dtype=np.float64).mean(0)
        self.radius = 0.5 * float(np.linalg.norm(mesh.extents))
        self._camera_node = None
        self._light_node = None

    def render(self, K: Intrinsics, obj2cam: Tensor, *, supersample: int = 1) -> tuple[Tensor, Tensor, Tensor]:
        """(rgb (H, W, 3) float32 in [0, 1], mask (H, W) float32 in {0, 1} (coverage in [0, 1] when
        supersampled), depth (H, W) float32 metres).

        ``obj2cam``: (4, 4) object-to-camera pose, OpenGL camera axes.  No gradient flows (rasterised).
        ``supersample``: see the module docs (1: plain MSAA render).
        """
        rgb, mask, depth = self.render_numpy(K, obj2cam, supersample=supersample)
        return torch.from_numpy(rgb), torch.from_numpy(mask), torch.from_numpy(depth)

    def render_numpy(
        self, K: Intrinsics, obj2cam: Tensor | np.ndarray, *, supersample: int = 1
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`render` as numpy float32 arrays (no torch ops: cheaper inside long loops).

        ``supersample`` > 1 renders the colour at that many times the resolution and averages in linear
        light, and returns the pixel's coverage as the mask (see the module docs); 1 is the plain MSAA render.
        """
        pyrender = import_pyrender()
        supersample = int(supersample)
        if supersample < 1:
            raise ValueError(f"supersample={supersample} must be an integer >= 1")
        if K.has_distortion:
            raise ValueError("render_mesh renders ideal pinhole images; K has lens distortion (undistort the photo first)")
        if isinstance(obj2cam, Tensor):
            obj2cam = obj2cam.detach().cpu().numpy()
        T = np.asarray(obj2cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"obj2cam must be a finite (4, 4) pose, got shape {tuple(T.shape)}")
        # Near/far planes hug the object: a tight range keeps the 24-bit depth buffer precise.
        centre_cam = T[:3, :3] @ self.centre + T[:3, 3]
        dist = -centre_cam[2]
        znear = max(dist - 2.0 * self.radius, 1e-3 * self.radius, 1e-4)
        zfar = max(dist + 2.0 * self.radius, znear + 4.0 * self.radius)
        cam = pyrender.IntrinsicsCamera(fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy, znear=znear, zfar=zfar)
        pose = np.eye(4)
        pose[:3, :3] = T[:3, :3].T
        pose[:3, 3] = -T[:3, :3].T @ T[:3, 3]
        if self._camera_node is not None:
            self.scene.remove_node(self._camera_node)
        self._camera_node = self.scene.add(cam, pose=pose)
        flags = pyrender.RenderFlags.RGBA
        match self.lighting:
            case "flat":
                flags |= pyrender.RenderFlags.FLAT
            case "lit":
                if self._light_node is not None:
                    self.scene.remove_node(self._light_node)
                # Light from the camera's upper left, travelling along -z of its node.
                tilt = trimesh.transformations.euler_matrix(math.radians(25.0), math.radians(-30.0), 0.0)
                self._light_node = self.scene.add(pyrender.DirectionalLight(intensity=3.0), pose=pose @ tilt)
            case _:
                assert_never(self.lighting)
        seg_flags = pyrender.RenderFlags.SEG
        seg_map = {self._mesh_node: (255, 255, 255)}
        if supersample > 1:
            # Colour and coverage at S x the resolution: the pixel's mask is the fraction of its S x S sample
            # centres that see the object.
            S = supersample
            self.scene.remove_node(self._camera_node)
            cam_hi = pyrender.IntrinsicsCamera(fx=K.fx * S, fy=K.fy * S, cx=K.cx * S, cy=K.cy * S, znear=znear, zfar=zfar)
            self._camera_node = self.scene.add(cam_hi, pose=pose)
            r_hi = offscreen_renderer(K.width * S, K.height * S)
            color_hi, _ = r_hi.render(self.scene, flags=flags)
            coverage = _hit(*r_hi.render(self.scene, flags=seg_flags, seg_node_map=seg_map))
            coverage = coverage.reshape(K.height, S, K.width, S).mean(axis=(1, 3))
            self.scene.remove_node(self._camera_node)
            self._camera_node = self.scene.add(cam, pose=pose)
        r = offscreen_renderer(K.width, K.height)
        if supersample == 1:
            color, _ = r.render(self.scene, flags=flags)
        # Second pass for mask and depth with multisampling off (pyrender's SEG mode): coverage and depth are
        # then sampled at the pixel centre, as a ray through (u + 0.5, v + 0.5) sees them.
        seg, depth = r.render(self.scene, flags=seg_flags, seg_node_map=seg_map)
        mask = _hit(seg, depth)
        depth = np.asarray(depth, dtype=np.float32) * mask
        if supersample > 1:
            return _linear_box_average(np.asarray(color_hi), coverage, supersample), coverage, depth
        return _unpremultiply(np.asarray(color), mask), mask, depth


def _hit(seg, depth) -> np.ndarray:
    """(H, W) float32 1 where a SEG pass saw the mesh (non-zero label and depth), else 0."""
    return ((np.asarray(seg)[..., 0] > 0) & (np.asarray(depth) > 0)).astype(np.float32)


def _srgb_to_linear_np(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def _linear_to_srgb_np(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def _linear_box_average(rgba_hi: np.ndarray, mask: np.ndarray, S: int) -> np.ndarray:
    """(H S, W S, 4) uint8 MSAA render over transparency -> object colour (H, W, 3) averaged in linear light.

    Each high-resolution pixel's straight colour is linearised, weighted by its coverage and averaged over its
    S x S block; dividing by the block's coverage gives the object's own colour (no background fringe).
    Masked pixels whose block saw nothing take their covered neighbours' mean (as :func:`_unpremultiply`).
    """
    h, w = mask.shape
    rgba = rgba_hi.astype(np.float32) / 255.0
    alpha = rgba[..., 3:]
    straight = np.where(alpha > 0, rgba[..., :3] / np.maximum(alpha, 1.0 / 255.0), 0.0).clip(0.0, 1.0)
    prem = (_srgb_to_linear_np(straight) * alpha).reshape(h, S, w, S, 3).mean(axis=(1, 3))
    cov = alpha.reshape(h, S, w, S, 1).mean(axis=(1, 3))
    covered = cov > 0
    rgb = np.where(covered, _linear_to_srgb_np(prem / np.maximum(cov, 1e-8)), 0.0).astype(np.float32)
    return _fill_and_premultiply(rgb, covered, mask)


@dataclass(frozen=True)
class DirectionalLight:
    """A light from direction ``direction`` (camera frame, OpenGL axes, pointing *toward* the light; +z is
    toward the camera) with linear RGB ``colour`` (irradiance on a surface facing it, relative to the flat
    render's 1)."""

    direction: tuple[float, float, float]
    colour: tuple[float, float, float]


def normals_from_depth(depth: np.ndarray, mask: np.ndarray, K: Intrinsics) -> np.ndarray:
    """Camera-space unit normals (H, W, 3) float32 (OpenGL axes, facing the camera) from a z-depth map.

    The pixel centres are back-projected with ``K`` and the normal is the cross product of the horizontal and
    vertical differences of neighbouring surface points (central where both neighbours are on the object,
    one-sided at its edge); 0 outside ``mask`` and where no neighbour is on the object.  Exact for planes,
    and to the pixel footprint for smooth surfaces; a crease gets the mean of its sides' normals.
    """
    z = np.asarray(depth, np.float64)
    m = (np.asarray(mask) > 0.5) & (z > 0)
    h, w = z.shape
    u = (np.arange(w) + 0.5 - K.cx) / K.fx
    v = (np.arange(h) + 0.5 - K.cy) / K.fy
    P = np.stack([u[None, :] * z, -v[:, None] * z, -z], axis=-1)  # OpenGL camera coordinates

    def diff(axis: int) -> np.ndarray:
        fwd = np.zeros_like(P)
        bwd = np.zeros_like(P)
        mf = np.zeros_like(m)
        mb = np.zeros_like(m)
        sl = lambda a, b: (slice(a, b), slice(None)) if axis == 0 else (slice(None), slice(a, b))  # noqa: E731
        fwd[sl(0, -1)] = P[sl(1, None)] - P[sl(0, -1)]
        mf[sl(0, -1)] = m[sl(1, None)] & m[sl(0, -1)]
        bwd[sl(1, None)] = P[sl(1, None)] - P[sl(0, -1)]
        mb[sl(1, None)] = m[sl(1, None)] & m[sl(0, -1)]
        both = (mf & mb)[..., None]
        return np.where(both, 0.5 * (fwd + bwd), np.where(mf[..., None], fwd, np.where(mb[..., None], bwd, 0.0)))

    du, dv = diff(1), diff(0)  # +u is image right (+x), +v is image down (-y)
    n = np.cross(dv, du)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(norm > 0, n / np.maximum(norm, 1e-20), 0.0)
    n = np.where((np.einsum("hwc,hwc->hw", n, P) > 0)[..., None], -n, n)  # face the camera (n . P < 0)
    return (n * m[..., None]).astype(np.float32)


def relight(
    rgb: np.ndarray, normals: np.ndarray, *, ambient: tuple[float, float, float], lights: tuple[DirectionalLight, ...] = ()
) -> np.ndarray:
    """Diffuse shading of a flat render: sRGB (H, W, 3) albedo x (ambient + sum of colour x max(0, n . l)).

    The flat render's colour is the texture's sRGB value, i.e. the diffuse albedo; it is linearised, multiplied
    by the irradiance, clipped to [0, 1] (a camera saturates) and encoded sRGB again.  ``ambient = (1, 1, 1)``
    with no lights gives the flat render back (a convex object under a uniform environment of radiance 1).
    Attached shadows only (n . l < 0); no cast shadows, no inter-reflection: exact for a convex object.
    """
    n = np.asarray(normals, np.float64)
    irr = np.broadcast_to(np.asarray(ambient, np.float64), n.shape).copy()
    for light in lights:
        d = np.asarray(light.direction, np.float64)
        d = d / np.linalg.norm(d)
        irr += np.maximum(n @ d, 0.0)[..., None] * np.asarray(light.colour, np.float64)
    lin = _srgb_to_linear_np(np.asarray(rgb, np.float64)) * irr
    return _linear_to_srgb_np(lin).astype(np.float32)


def _box3(x: np.ndarray) -> np.ndarray:
    """Sum over each pixel's 3x3 neighbourhood of (H, W, C), zero-padded."""
    p = np.pad(x, ((1, 1), (1, 1), (0, 0)))
    h, w = x.shape[:2]
    return sum(p[i : i + h, j : j + w] for i in range(3) for j in range(3))


def _unpremultiply(rgba: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Object colour (H, W, 3) float32 inside ``mask`` from an MSAA-resolved uint8 RGBA image over transparency.

    The resolve averages 4 samples, so colour is premultiplied by coverage alpha; dividing gives the object's
    own colour.  A masked pixel none of whose 4 samples was covered (a sliver) takes its covered neighbours'
    mean colour.  (numpy, not torch: these are tiny images and torch's thread pool costs more than the work.)
    """
    rgba = rgba.astype(np.float32) / 255.0
    alpha = rgba[..., 3:]
    covered = alpha > 0
    rgb = np.where(covered, rgba[..., :3] / np.maximum(alpha, 1.0 / 255.0), 0.0).clip(0.0, 1.0)
    return _fill_and_premultiply(rgb, covered, mask)


def _fill_and_premultiply(rgb: np.ndarray, covered: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Straight colour (H, W, 3) -> ``rgb * mask`` on 8-bit levels; masked pixels the colour pass did not cover
    (``covered`` (H, W, 1) false) take their covered 3x3 neighbours' mean colour first."""
    holes = (mask > 0) & ~covered[..., 0]
    if holes.any():
        w = covered.astype(np.float32)
        fill = _box3(rgb * w) / np.maximum(_box3(w), 1e-6)
        rgb = np.where(holes[..., None], fill, rgb)
    return _quantise(rgb * mask[..., None]).astype(np.float32)


def _quantise(x):
    """Round to 8-bit levels (k / 255): what a camera's PNG holds, so written datasets load back bit-identical."""
    return (x * 255.0).round() / 255.0


def _mesh_key(mesh: trimesh.Trimesh, lighting: str) -> tuple:
    """Identity of what a :class:`MeshRenderer` uploaded: the mesh object, its geometry and UV bytes, its image."""
    h = hashlib.blake2b(digest_size=16)
    for a in (mesh.vertices, mesh.faces, getattr(mesh.visual, "uv", None)):
        if a is not None:
            h.update(np.ascontiguousarray(a).tobytes())
    return (id(mesh), lighting, h.hexdigest(), id(material_image(mesh)))


_LAST: dict = {}  # the most recent (key, mesh weakref, MeshRenderer) of render_mesh


def render_mesh(
    mesh: trimesh.Trimesh, K: Intrinsics, obj2cam: Tensor, *, lighting: Lighting = "flat", supersample: int = 1
) -> tuple[Tensor, Tensor, Tensor]:
    """Render one view of a textured mesh: (rgb (H, W, 3), mask (H, W), depth (H, W)); see the module docs.

    Repeated calls with the same, unchanged mesh reuse its uploaded texture (a 4096^2 texture takes about a
    second to upload); a changed geometry, UV map or texture image object is uploaded afresh.  For many views
    a :class:`MeshRenderer` built once is the explicit way.
    """
    key = _mesh_key(mesh, lighting)
    last = _LAST.get("entry")
    if last is not None and last[0] == key and last[1]() is mesh:
        renderer = last[2]
    else:
        renderer = MeshRenderer(mesh, lighting)
        _LAST["entry"] = (key, weakref.ref(mesh), renderer)
    return renderer.render(K, obj2cam, supersample=supersample)


def fibonacci_directions(count: int, layout: Literal["sphere", "hemisphere"] = "sphere") -> Tensor:
    """Unit directions (count, 3) float64 spread evenly on the sphere (or the z >= 0 hemisphere), Fibonacci lattice."""
    if count < 1:
        raise ValueError(f"count={count} must be >= 1")
    i = torch.arange(count, dtype=torch.float64) + 0.5
    match layout:
        case "sphere":
            z = 1.0 - 2.0 * i / count
        case "hemisphere":
            z = 1.0 - i / count
        case _:
            assert_never(layout)
    golden = math.pi * (3.0 - math.sqrt(5.0))
    phi = golden * i
    r = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


def look_at(eye: Tensor, target: Tensor, up: Tensor | None = None) -> Tensor:
    """Camera-to-world pose (4, 4) float64, OpenGL axes, at ``eye`` looking at ``target``.

    ``up`` defaults to +z (the can's axis); when the viewing direction is (nearly) parallel to it, +y is used.
    """
    eye, target = torch.as_tensor(eye, dtype=torch.float64), torch.as_tensor(target, dtype=torch.float64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64) if up is None else torch.as_tensor(up, dtype=torch.float64)
    back = eye - target
    norm = torch.linalg.norm(back)
    if norm <= 0:
        raise ValueError("look_at: eye and target coincide")
    back = back / norm
    if torch.linalg.norm(torch.linalg.cross(up, back)) < 1e-6:
        up = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    right = torch.linalg.cross(up, back)
    right = right / torch.linalg.norm(right)
    true_up = torch.linalg.cross(back, right)
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, true_up, back, eye
    return c2w


@dataclass(frozen=True)
class ViewCameras:
    """The cameras of :func:`render_views`: how many, where around the object, and their images."""

    count: int = 100
    """Directions spread evenly (a Fibonacci lattice) around the mesh's box centre."""
    resolution: tuple[int, int] | list[int] = (128, 128)
    """(width, height) in pixels."""
    fov_deg: float = 40.0
    """Horizontal field of view."""
    distance: float = 0.3
    """Metres from the box centre."""
    layout: Literal["sphere", "hemisphere"] = "sphere"
    """Whole sphere, or the upper (+z) hemisphere only."""
    seed: int = 0
    """Rotates the lattice about the axis by a seeded random angle."""


def render_views(
    mesh: trimesh.Trimesh,
    *,
    cameras: ViewCameras = ViewCameras(),
    background: tuple[float, float, float] | list[float] = (0.0, 0.0, 0.0),
    supersample: int = 1,
    progress: bool = False,
) -> ViewDataset:
    """Views of the mesh from ``cameras.count`` directions spread evenly around its box centre, at
    ``cameras.distance`` metres, rendered flat (the unlit texture colour, module docs).

    Args:
        cameras: their number, distance, layout, lattice seed, resolution and field of view (:class:`ViewCameras`).
        background: colour (3,) in [0, 1] shown where the mask is 0.
        supersample: colour pass at this many times the resolution, averaged in linear light (module docs).
        progress: a progress bar on stderr (:func:`codesign.progress.bar`).

    Returns:
        :class:`ViewDataset` with images (N, H, W, 3) on 8-bit levels (k / 255), masks, z-depths, c2w
        (N, 4, 4) float32 in the mesh's frame, names ``images/r_000.png`` ... and the mesh's padded AABB.
    """
    count, resolution, fov_deg, distance = cameras.count, cameras.resolution, cameras.fov_deg, cameras.distance
    w, h = int(resolution[0]), int(resolution[1])
    if w < 1 or h < 1:
        raise ValueError(f"resolution={resolution} must be positive (width, height)")
    if not 0.0 < fov_deg < 180.0:
        raise ValueError(f"fov_deg={fov_deg} must be in (0, 180)")
    if len(background) != 3:
        raise ValueError(f"background={background} must be an RGB triple in [0, 1]")
    renderer = MeshRenderer(mesh)
    if distance <= renderer.radius:
        raise ValueError(f"distance={distance} m puts the camera inside the object's bounding sphere (radius {renderer.radius:.3f} m)")
    K = Intrinsics.from_fov(math.radians(fov_deg), w, h)
    gen = torch.Generator().manual_seed(int(cameras.seed))
    spin = float(torch.rand((), generator=gen, dtype=torch.float64)) * 2.0 * math.pi
    dirs = fibonacci_directions(count, cameras.layout)
    rot = torch.tensor([[math.cos(spin), -math.sin(spin), 0.0], [math.sin(spin), math.cos(spin), 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    dirs = dirs @ rot.T
    centre = torch.as_tensor(renderer.centre, dtype=torch.float64)
    bg = np.array([float(c) for c in background], dtype=np.float32)
    images = np.empty((count, h, w, 3), dtype=np.float32)
    masks = np.empty((count, h, w), dtype=np.float32)
    depths = np.empty((count, h, w), dtype=np.float32)
    c2ws = torch.empty((count, 4, 4), dtype=torch.float32)
    for i, d in enumerate(bar(dirs, desc="render views", total=count, unit="view", enabled=progress)):
        c2w = look_at(centre + distance * d, centre)
        rgb, masks[i], depths[i] = renderer.render_numpy(K, invert_pose(c2w), supersample=supersample)
        images[i] = _quantise(rgb + (1.0 - masks[i][..., None]) * bg)
        c2ws[i] = c2w
    return ViewDataset(
        images=torch.from_numpy(images),
        intrinsics=[K] * count,
        c2w=c2ws,
        masks=torch.from_numpy(masks),
        depths=torch.from_numpy(depths),
        names=[f"images/r_{i:03d}.png" for i in range(count)],
        aabb=mesh_aabb(mesh),
        background=tuple(float(c) for c in background),
    )


def synthesise_dataset(mesh: trimesh.Trimesh, out_dir: str | Path, **kwargs) -> Path:
    """Render views (``render_views(mesh, **kwargs)``) and write them as a Blender/nerfstudio dataset folder.

    Returns the path of the written ``transforms.json`` (see :func:`codesign.data.blender.write_transforms`).
    """
    from codesign.data.blender import write_transforms

    views = render_views(mesh, **kwargs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = write_transforms(views, out)
    return Path(written) if written is not None else out / "transforms.json"
