"""The default scene's object: a procedural, UV-textured soup can, and loading any textured mesh.

The can follows the YCB model's axis convention (checked on ``005_tomato_soup_can/textured.obj``: the can's
axis is the mesh's +z, units are metres, 0.068 x 0.068 x 0.102 m). Unlike the YCB file, whose origin sits at
one corner of the scan, the procedural can is centred at the origin; everything downstream (views, frames)
aims at the centre of the mesh's bounding box, so both meshes behave alike.

Texture atlas (``S x S`` pixels, trimesh/OpenGL UV convention: ``v = 0`` is the image's *bottom* row):

* side (label):  ``u in [0, 1]`` (angle / 2 pi), ``v in [1/3, 1]`` (height fraction, bottom to top);
* top cap:       disc inscribed in ``u in [0, 1/3], v in [0, 1/3]``;
* bottom cap:    disc inscribed in ``u in [1/3, 2/3], v in [0, 1/3]``.

The side's seam (angle 0 = 2 pi) has duplicated vertices, so the UVs never wrap.

Example:
    >>> can = make_can(label_hue_deg=120.0)
    >>> can.visual.uv.shape[1], tuple(round(float(e), 3) for e in can.extents)
    (2, (0.068, 0.068, 0.102))
"""

from __future__ import annotations

import colorsys
from pathlib import Path
from urllib.parse import parse_qsl

import numpy as np
import torch
import trimesh
from PIL import Image
from torch import Tensor

from codesign.errors import InputError, MissingInputError

__all__ = ["make_can", "can_texture", "load_mesh", "mesh_aabb", "material_image", "mesh_texture", "DEFAULT_LABEL_HUE_DEG"]

DEFAULT_LABEL_HUE_DEG = 210.0
"""Hue (degrees) of the default can's main label band: a blue can."""

# Atlas regions in UV units.
_SIDE_V0 = 1.0 / 3.0
_CAP_SIZE = 1.0 / 3.0
# Share of the label height (from the top and bottom) drawn as metallic rim.
_RIM = 0.07


def _hsv(h_deg: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb((h_deg % 360.0) / 360.0, s, v), dtype=np.float64)


def _draw_label(w: int, h: int, hue: float, rng: np.random.Generator) -> np.ndarray:
    """Label image (h, w, 3) float in [0, 1]: rims, colour bands, glyph-like marks.  Row 0 is the can's top."""
    img = np.empty((h, w, 3), dtype=np.float64)
    main = _hsv(hue, 0.80, 0.80)
    dark = _hsv(hue, 0.85, 0.25)
    white = np.array([0.95, 0.95, 0.93])
    rim = np.array([0.62, 0.63, 0.65])
    # Bands as (end fraction from top, colour); the main colour covers most of the label.
    bands = [
        (_RIM, rim),
        (0.12, white),
        (0.40, main),
        (0.52, white),
        (0.62, dark),
        (0.88, main),
        (1.0 - _RIM, white),
        (1.0, rim),
    ]
    start = 0
    for end_frac, colour in bands:
        end = int(round(end_frac * h))
        img[start:end] = colour
        start = end
    # Fine grooves on the rims: alternate slightly darker rows.
    rim_rows = np.r_[0 : int(round(_RIM * h)), int(round((1.0 - _RIM) * h)) : h]
    img[rim_rows[::3]] *= 0.8

    def glyph_line(y0: float, y1: float, colour: np.ndarray, density: float) -> None:
        """Rows of small rectangles and strokes, like printed text, between fractions y0 and y1."""
        r0, r1 = int(round(y0 * h)), int(round(y1 * h))
        gh = max(r1 - r0, 2)
        x = int(rng.integers(0, max(w // 16, 1)))
        while x < w:
            gw = int(rng.integers(max(gh // 4, 1), max(gh // 2, 2) + 1))
            if rng.random() < density:
                kind = rng.integers(0, 3)
                if kind == 0:  # solid block
                    img[r0:r1, x : x + gw] = colour
                elif kind == 1:  # vertical stroke + top bar
                    sw = max(gw // 3, 1)
                    img[r0:r1, x : x + sw] = colour
                    img[r0 : r0 + max(gh // 4, 1), x : x + gw] = colour
                else:  # ring-like box
                    t = max(gh // 6, 1)
                    img[r0 : r0 + t, x : x + gw] = colour
                    img[r1 - t : r1, x : x + gw] = colour
                    img[r0:r1, x : x + t] = colour
                    img[r0:r1, max(x + gw - t, x) : x + gw] = colour
            x += gw + max(gh // 5, 1)
            if rng.random() < 0.15:  # word gap
                x += gh

    glyph_line(0.20, 0.32, white, 0.9)  # big title on the main band
    glyph_line(0.545, 0.59, white, 0.8)  # small print on the dark band
    glyph_line(0.92 - 0.08, 0.90, dark, 0.7)  # fine print near the bottom
    return img


def _draw_cap(n: int, rng: np.random.Generator) -> np.ndarray:
    """Metallic lid (n, n, 3): grey disc with concentric pressed rings and a faint brushed noise."""
    yy, xx = np.mgrid[0:n, 0:n]
    r = np.hypot(xx + 0.5 - n / 2, yy + 0.5 - n / 2) / (n / 2)
    grey = 0.70 - 0.08 * r
    rings = (np.abs(r - 0.92) < 0.03) | (np.abs(r - 0.80) < 0.015) | (np.abs(r - 0.35) < 0.01)
    grey = np.where(rings, grey * 0.7, grey)
    grey = grey + 0.02 * rng.standard_normal((n, n))
    return np.repeat(np.clip(grey, 0.0, 1.0)[..., None], 3, axis=-1) * np.array([1.0, 1.0, 1.03])


def can_texture(*, label_hue_deg: float = DEFAULT_LABEL_HUE_DEG, seed: int = 0, texture_size: int = 512) -> Image.Image:
    """The can's texture atlas as an RGB PIL image (see the module docstring for the layout).

    Deterministic: the same arguments give the same bytes on every machine (numpy's PCG64 stream).
    """
    if texture_size < 48:
        raise InputError(f"texture_size={texture_size} is too small for the can's atlas; use >= 48")
    s = int(texture_size)
    rng = np.random.default_rng(seed)
    atlas = np.zeros((s, s, 3), dtype=np.float64)
    side_h = s - int(round(_CAP_SIZE * s))
    atlas[:side_h] = _draw_label(s, side_h, label_hue_deg, rng)
    c = int(round(_CAP_SIZE * s))
    cap_rows = slice(s - c, s)
    atlas[cap_rows, 0:c] = _draw_cap(c, rng)  # top cap
    atlas[cap_rows, c : 2 * c] = _draw_cap(c, rng)  # bottom cap
    atlas[cap_rows, 2 * c :] = 0.5
    return Image.fromarray(np.round(np.clip(atlas, 0.0, 1.0) * 255.0).astype(np.uint8), mode="RGB")


def make_can(
    *,
    radius: float = 0.034,
    height: float = 0.102,
    label_hue_deg: float = DEFAULT_LABEL_HUE_DEG,
    seed: int = 0,
    texture_size: int = 512,
    segments: int = 64,
) -> trimesh.Trimesh:
    """A closed, UV-textured cylinder (side + both caps) the size of the YCB soup can.

    Axis +z, centred at the origin, metres.  Faces wind counter-clockwise seen from outside (outward normals).
    The mesh carries ``TextureVisuals(uv, image)``, so ``mesh.export("can.obj")`` writes OBJ + MTL + PNG and
    ``trimesh.load("can.obj", process=False)`` gives back the same UVs.

    Args:
        radius, height: metres.
        label_hue_deg: hue of the label's main colour band (0 red, 120 green, 210 blue).
        seed: seed of the glyph layout and lid noise.
        texture_size: atlas edge in pixels.
        segments: facets around the axis.
    """
    if segments < 3:
        raise InputError(f"segments={segments} must be >= 3")
    if not (radius > 0 and height > 0):
        raise InputError(f"radius={radius} and height={height} must be positive")
    n = int(segments)
    theta = np.linspace(0.0, 2.0 * np.pi, n + 1)  # n + 1 columns: the seam column is duplicated
    cos, sin = np.cos(theta), np.sin(theta)
    z0, z1 = -0.5 * height, 0.5 * height

    # Side: bottom ring then top ring, n + 1 vertices each.
    side_v = np.concatenate(
        [np.stack([radius * cos, radius * sin, np.full(n + 1, z0)], -1), np.stack([radius * cos, radius * sin, np.full(n + 1, z1)], -1)]
    )
    u = theta / (2.0 * np.pi)
    side_uv = np.concatenate([np.stack([u, np.full(n + 1, _SIDE_V0)], -1), np.stack([u, np.ones(n + 1)], -1)])
    i = np.arange(n)
    b0, b1, t0, t1 = i, i + 1, i + n + 1, i + n + 2
    side_f = np.concatenate([np.stack([b0, b1, t1], -1), np.stack([b0, t1, t0], -1)])

    faces, verts, uvs = [side_f], [side_v], [side_uv]
    offset = len(side_v)
    # Caps: a centre vertex plus a ring of n vertices (the ring needs no seam: the disc map is continuous).
    half = 0.5 * _CAP_SIZE
    rad_uv = 0.48 * _CAP_SIZE
    for z, u_centre, up in ((z1, half, True), (z0, _CAP_SIZE + half, False)):
        ring = np.stack([radius * cos[:n], radius * sin[:n], np.full(n, z)], -1)
        cv = np.concatenate([[[0.0, 0.0, z]], ring])
        # Seen from outside (above the top, below the bottom) the disc is not mirrored.
        su = u_centre + rad_uv * cos[:n]
        sv = half + rad_uv * (sin[:n] if up else -sin[:n])
        cuv = np.concatenate([[[u_centre, half]], np.stack([su, sv], -1)])
        centre, a, b = np.zeros(n, dtype=np.int64), 1 + i, 1 + (i + 1) % n
        f = np.stack([centre, a, b], -1) if up else np.stack([centre, b, a], -1)
        faces.append(f + offset)
        verts.append(cv)
        uvs.append(cuv)
        offset += len(cv)

    image = can_texture(label_hue_deg=label_hue_deg, seed=seed, texture_size=texture_size)
    material = trimesh.visual.material.SimpleMaterial(image=image, diffuse=[255, 255, 255, 255], ambient=[255, 255, 255, 255])
    visual = trimesh.visual.TextureVisuals(uv=np.concatenate(uvs), image=image, material=material)
    return trimesh.Trimesh(vertices=np.concatenate(verts), faces=np.concatenate(faces), visual=visual, process=False)


def _parse_procedural(spec: str) -> trimesh.Trimesh:
    name, _, query = spec[len("procedural:") :].partition("?")
    if name != "can":
        raise InputError(f"unknown procedural object {name!r} in mesh spec {spec!r}; known: 'procedural:can'")
    keys = {"hue": ("label_hue_deg", float), "radius": ("radius", float), "height": ("height", float),
            "seed": ("seed", int), "texture_size": ("texture_size", int), "segments": ("segments", int)}
    kwargs: dict = {}
    for key, value in parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)):
        if key not in keys:
            raise InputError(f"unknown option {key!r} in mesh spec {spec!r}; known: {sorted(keys)}")
        arg, cast = keys[key]
        try:
            kwargs[arg] = cast(value)
        except ValueError:
            raise InputError(f"option {key}={value!r} in mesh spec {spec!r} is not a {cast.__name__}") from None
    return make_can(**kwargs)


def material_image(mesh: trimesh.Trimesh) -> Image.Image | None:
    """The base-colour texture of the mesh's material (OBJ ``map_Kd`` or glTF ``baseColorTexture``), or None."""
    mat = getattr(mesh.visual, "material", None)
    image = getattr(mat, "image", None)
    return image if image is not None else getattr(mat, "baseColorTexture", None)


def mesh_texture(mesh: trimesh.Trimesh) -> Image.Image:
    """The texture image of a UV-textured mesh, or a ValueError saying what is missing."""
    visual = mesh.visual
    if not isinstance(visual, trimesh.visual.TextureVisuals) or visual.uv is None:
        raise ValueError("mesh has no UV texture (TextureVisuals with uv); load it with codesign.data.procedural.load_mesh")
    image = material_image(mesh)
    if image is None:
        raise ValueError("mesh's material has no texture image")
    return image


TEXTURED_MESH_FORMATS = ".obj (with its .mtl and texture image), .glb, .gltf or .ply (with a texture)"
"""The mesh files whose UV texture :func:`load_mesh` reads (named in its error for a file of another type)."""


def load_mesh(spec: str, base_dir: str | Path | None = None) -> trimesh.Trimesh:
    """A UV-textured triangle mesh from a scene file's ``object.mesh`` entry.

    Args:
        spec: ``"procedural:can"`` (options as a query: ``"procedural:can?hue=120&seed=3"``; keys ``hue``,
            ``radius``, ``height``, ``seed``, ``texture_size``, ``segments``) or a mesh file path (OBJ, glTF, ...).
        base_dir: folder that relative paths are relative to (the scene file's folder); default: the cwd.

    The file is loaded with ``process=False`` so vertices are not merged across UV seams.

    Raises:
        MissingInputError (a FileNotFoundError): the mesh file does not exist.
        InputError (a ValueError): unknown procedural spec, a file that is not a mesh format or cannot be
            parsed, one that holds no triangles, or a mesh without UV texture.
    """
    if spec.startswith("procedural:"):
        return _parse_procedural(spec)
    path = Path(spec).expanduser()
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    if not path.is_file():
        raise MissingInputError(f"mesh file {path} not found (object.mesh = {spec!r})")
    suffix = path.suffix.lower()
    if suffix.lstrip(".") not in trimesh.available_formats():
        raise InputError(f"mesh file {path}: {suffix or 'a file without a suffix'} is not a mesh format; "
                         f"textured meshes load from {TEXTURED_MESH_FORMATS}")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as exc:  # noqa: BLE001 - whatever trimesh's parser raises on the user's file, it is the file
        msg = str(exc).strip().splitlines()
        raise InputError(f"mesh file {path} cannot be read as {suffix[1:].upper()} "
                         f"({type(exc).__name__}: {msg[0] if msg else 'no message'})") from exc
    if isinstance(loaded, trimesh.Scene):
        # dump() applies each node's scene-graph transform, so the mesh sits where the file places it.
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if len(geoms) != 1:
            raise InputError(f"mesh file {path} holds {len(geoms)} meshes; export the object as a single textured mesh")
        loaded = geoms[0]
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InputError(f"mesh file {path} holds no triangle mesh")
    visual = loaded.visual
    has_uv = isinstance(visual, trimesh.visual.TextureVisuals) and visual.uv is not None and len(visual.uv) == len(loaded.vertices)
    if not has_uv or material_image(loaded) is None:
        raise InputError(f"mesh file {path} has no UV texture (need per-vertex UVs and a texture image, e.g. OBJ + MTL map_Kd)")
    return loaded


def mesh_aabb(mesh: trimesh.Trimesh, pad: float = 0.05) -> Tensor:
    """Axis-aligned box (2, 3) float32 ``[min, max]`` around the mesh, grown by ``pad`` x its largest extent per side."""
    lo, hi = np.asarray(mesh.bounds, dtype=np.float64)
    margin = pad * float(np.max(hi - lo))
    return torch.tensor(np.stack([lo - margin, hi + margin]), dtype=torch.float32)
