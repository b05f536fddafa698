"""Bake the perturbation into the mesh's UV texture, export it, and check the bake against the NeRF.

For each texel of the texture (trimesh/OpenGL UV convention: ``v = 0`` is the image's bottom row, texel
``(row, col)`` has its centre at ``u = (col + 0.5) / W``, ``v = 1 - (row + 0.5) / H``) the triangles are
rasterised in UV space: texel centres inside a triangle get barycentric coordinates ``b``, the surface point
``x = Σ b_k V_k``. The field's colour change Δ is queried at ``x`` itself (Δ is a smooth, view-independent 3D
field that is the same just inside and on the surface).

Only the *change* is baked: ``texture_after = apply_delta(texture_before, Δ(x))``. The perturbation is smooth (a
coarse grid), while the original texture carries print detail finer than any NeRF resolves; adding Δ to the
original texels keeps that detail and changes exactly what the optimiser changed, and at Δ = 0 the texture is
returned unchanged bit for bit.

Texels not covered by any triangle keep the original colour, except a ``gutter_px`` wide band around the
charts, which takes the Δ of the nearest covered texel so that bilinear texture filtering at chart seams does
not mix in unchanged colours. With ``texture_size`` smaller than the texture, Δ is evaluated at that size and
upsampled bilinearly onto the full-size texture (Δ is smooth), which keeps the original size and detail.

Example:
    >>> from codesign.data.procedural import make_can
    >>> can = make_can(texture_size=64, segments=8)
    >>> tex = bake_texture(lambda x: torch.zeros_like(x), can)
    >>> tex.size
    (64, 64)
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
import trimesh
from PIL import Image
from torch import Tensor

from codesign.data.procedural import mesh_texture as _mesh_texture
from codesign.io import atomic_write_bytes
from codesign.progress import bar
from codesign.fields.perturbation import apply_delta

__all__ = ["texel_surface_points", "bake_texture", "export_textured_mesh", "bake_check", "mesh_texture"]

# Texel centres this far outside a triangle (in barycentric units) still count as inside: the edge a texel
# centre lies exactly on belongs to both neighbours, and rounding must not drop it from both.
_BARY_TOL = 1e-9
# Upper bound on candidate texels per rasterisation chunk (bounds memory at ~50 bytes per candidate).
_CHUNK = 2_000_000


def mesh_texture(mesh: trimesh.Trimesh) -> Image.Image:
    """The mesh's base-colour texture (PIL, RGB), or a ValueError naming what is missing."""
    if getattr(mesh.visual, "uv", None) is not None and len(mesh.visual.uv) != len(mesh.vertices):
        raise ValueError(f"mesh has {len(mesh.visual.uv)} UVs for {len(mesh.vertices)} vertices; load it with process=False")
    return _mesh_texture(mesh).convert("RGB")


def texel_surface_points(
    mesh: trimesh.Trimesh, width: int, height: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rasterise the mesh's UV charts at ``width x height``.

    Returns:
        ``rows, cols`` (T,) int texel indices, ``points`` (T, 3) float64 surface points, ``normals`` (T, 3)
        unit normals (interpolated vertex normals), one entry per covered texel (a texel claimed by two
        triangles, on a shared edge, appears once).
    """
    uv = np.asarray(mesh.visual.uv, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    vnorm = np.asarray(mesh.vertex_normals, dtype=np.float64)
    # Texel-space coordinates: x = u W - 0.5, y = (1 - v) H - 0.5 so texel (row, col) centre is (col, row).
    tx = uv[:, 0] * width - 0.5
    ty = (1.0 - uv[:, 1]) * height - 0.5
    fx, fy = tx[faces], ty[faces]  # (F, 3)
    c0 = np.clip(np.ceil(fx.min(1)), 0, width - 1).astype(np.int64)
    c1 = np.clip(np.floor(fx.max(1)), 0, width - 1).astype(np.int64)
    r0 = np.clip(np.ceil(fy.min(1)), 0, height - 1).astype(np.int64)
    r1 = np.clip(np.floor(fy.max(1)), 0, height - 1).astype(np.int64)
    nw = np.maximum(c1 - c0 + 1, 0)
    nh = np.maximum(r1 - r0 + 1, 0)
    # Triangles whose bbox holds no texel centre (or that lie outside the atlas) produce nothing.
    nw[fx.max(1) < 0] = 0
    nw[fx.min(1) > width - 1] = 0
    nh[fy.max(1) < 0] = 0
    nh[fy.min(1) > height - 1] = 0
    counts = nw * nh
    out_r, out_c, out_p, out_n = [], [], [], []
    start = 0
    csum = np.cumsum(counts)
    while start < len(faces):
        base = csum[start - 1] if start > 0 else 0
        stop = int(np.searchsorted(csum, base + _CHUNK, side="right"))
        stop = max(stop, start + 1)
        idx = np.arange(start, stop)
        cnt = counts[idx]
        if cnt.sum() > 0:
            f = np.repeat(idx, cnt)
            local = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            col = c0[f] + local % nw[f]
            row = r0[f] + local // nw[f]
            ax, ay = fx[f, 0], fy[f, 0]
            e1x, e1y = fx[f, 1] - ax, fy[f, 1] - ay
            e2x, e2y = fx[f, 2] - ax, fy[f, 2] - ay
            det = e1x * e2y - e2x * e1y
            ok = np.abs(det) > 1e-14  # UV-degenerate triangles cover no texels
            safe = np.where(ok, det, 1.0)
            px, py = col - ax, row - ay
            b1 = (px * e2y - e2x * py) / safe
            b2 = (e1x * py - px * e1y) / safe
            b0 = 1.0 - b1 - b2
            inside = ok & (b0 >= -_BARY_TOL) & (b1 >= -_BARY_TOL) & (b2 >= -_BARY_TOL)
            f, row, col = f[inside], row[inside], col[inside]
            bary = np.stack([b0[inside], b1[inside], b2[inside]], -1)
            tri = faces[f]
            out_p.append(np.einsum("tk,tkd->td", bary, verts[tri]))
            out_n.append(np.einsum("tk,tkd->td", bary, vnorm[tri]))
            out_r.append(row)
            out_c.append(col)
        start = stop
    if not out_r:
        z = np.zeros((0, 3))
        return np.zeros(0, np.int64), np.zeros(0, np.int64), z, z
    rows, cols = np.concatenate(out_r), np.concatenate(out_c)
    pts, nrm = np.concatenate(out_p), np.concatenate(out_n)
    # One entry per texel: keep the last writer (shared edges map to the same 3D point anyway).
    key = rows * width + cols
    _, first = np.unique(key[::-1], return_index=True)
    keep = len(key) - 1 - first
    nrm = nrm[keep]
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
    return rows[keep], cols[keep], pts[keep], nrm


def _field_device(fn) -> torch.device:
    """Device of a field (an nn.Module or a bound method of one); CPU for plain functions."""
    owner = fn if isinstance(fn, torch.nn.Module) else getattr(fn, "__self__", None)
    if isinstance(owner, torch.nn.Module):
        for t in list(owner.parameters()) + list(owner.buffers()):
            return t.device
    return torch.device("cpu")


def _query(fn: Callable, x: Tensor, chunk: int, progress: bool = False) -> Tensor:
    outs = []
    shown = bar(desc="bake texture", total=x.shape[0], unit="texel", unit_scale=True, enabled=progress)
    for i in range(0, x.shape[0], chunk):
        xs = x[i : i + chunk]
        v = fn(xs)
        if v.shape != xs.shape:
            raise ValueError(f"the bake field must return (N, 3) colours/deltas, got {tuple(v.shape)} for {tuple(xs.shape)}")
        outs.append(v.detach().to(torch.float32).cpu())
        shown.update(xs.shape[0])
    shown.close()
    return torch.cat(outs) if outs else torch.zeros(0, 3)


def _dilate(values: Tensor, covered: Tensor, steps: int) -> tuple[Tensor, Tensor]:
    """Spread (H, W, C) values into uncovered texels, ``steps`` texels (8-neighbour mean), for gutters."""
    v = (values * covered[..., None]).permute(2, 0, 1)[None]
    m = covered.to(values.dtype)[None, None]
    for _ in range(steps):
        num = F.avg_pool2d(v, 3, stride=1, padding=1, count_include_pad=False)
        den = F.avg_pool2d(m, 3, stride=1, padding=1, count_include_pad=False)
        grow = (den > 0) & (m == 0)
        v = torch.where(grow, num / den.clamp_min(1e-12), v)
        m = torch.where(grow, torch.ones_like(m), m)
    return v[0].permute(1, 2, 0), m[0, 0] > 0


@torch.no_grad()
def bake_texture(
    field_fn_rgb: Callable,
    mesh: trimesh.Trimesh,
    *,
    texture_size: int | tuple[int, int] | None = None,
    gutter_px: int = 2,
    chunk: int = 2**16,
    progress: bool = False,
) -> Image.Image:
    """Bake the field into the mesh's texture (module doc) and return the new texture (same size, RGB).

    Args:
        field_fn_rgb: ``Δ(x (N, 3)) -> (N, 3)`` (e.g. ``PerturbationField.delta_rgb``), evaluated on the device
            of its module's parameters (CPU for a plain function).
        mesh: UV-textured mesh in the object frame (the frame the field lives in).
        texture_size: resolution ``S`` or ``(W, H)`` at which the field is evaluated (None: the texture's own).
        gutter_px: width of the gutter band around the charts that also gets the change.
        chunk: texels per field evaluation.
        progress: a progress bar on stderr over the texels the field is evaluated at.
    """
    before = mesh_texture(mesh)
    W, H = before.size
    if texture_size is None:
        w, h = W, H
    elif isinstance(texture_size, int):
        w, h = texture_size, texture_size
    else:
        w, h = (int(s) for s in texture_size)
    if w < 1 or h < 1:
        raise ValueError(f"texture_size must be positive, got {texture_size}")
    rows, cols, pts, _ = texel_surface_points(mesh, w, h)
    x = torch.as_tensor(pts, dtype=torch.float32, device=_field_device(field_fn_rgb))
    vals = _query(field_fn_rgb, x, chunk, progress)
    r_t, c_t = torch.as_tensor(rows), torch.as_tensor(cols)
    grid = torch.zeros(h, w, 3)
    covered = torch.zeros(h, w, dtype=torch.bool)
    grid[r_t, c_t] = vals
    covered[r_t, c_t] = True
    grid, covered = _dilate(grid, covered, gutter_px)
    src = np.asarray(before, dtype=np.uint8)
    arr = src.copy()
    # Bands of output rows keep memory at O(band x W) for 4096² textures.
    for y0, y1, g_band, c_band in _upsampled_bands(grid, covered, W, H):
        tex = torch.from_numpy(src[y0:y1].astype(np.float32) / 255.0)
        out = torch.where(c_band[..., None], apply_delta(tex, g_band), tex)
        arr[y0:y1] = np.round(out.numpy() * 255.0).clip(0, 255).astype(np.uint8)
    return Image.fromarray(arr, mode="RGB")


def _upsampled_bands(grid: Tensor, covered: Tensor, W: int, H: int, band: int = 256):
    """Yield ``(y0, y1, values (b, W, C), covered (b, W))`` of ``grid`` (h, w, C) resized to H x W.

    Values are resized bilinearly (half-pixel centres, as ``F.interpolate(align_corners=False)``), the coverage
    with nearest neighbours; at equal size both are returned unchanged.
    """
    h, w = covered.shape
    if (h, w) == (H, W):
        for y0 in range(0, H, band):
            y1 = min(H, y0 + band)
            yield y0, y1, grid[y0:y1], covered[y0:y1]
        return

    def axis(n_out: int, n_in: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        pos = ((torch.arange(n_out, dtype=torch.float64) + 0.5) * n_in / n_out - 0.5).clamp(0, n_in - 1)
        i0 = pos.floor().long()
        i1 = (i0 + 1).clamp_max(n_in - 1)
        near = ((torch.arange(n_out, dtype=torch.float64) + 0.5) * n_in / n_out).floor().long().clamp_max(n_in - 1)
        return i0, i1, (pos - i0).to(grid.dtype), near

    x0, x1, wx, xn = axis(W, w)
    ya, yb, wy, yn = axis(H, h)
    wx = wx[:, None]
    for y0 in range(0, H, band):
        y1 = min(H, y0 + band)
        top = grid[ya[y0:y1]]
        bot = grid[yb[y0:y1]]
        t = wy[y0:y1, None, None]
        rows = top * (1 - t) + bot * t  # (b, w, C)
        vals = rows[:, x0] * (1 - wx) + rows[:, x1] * wx
        yield y0, y1, vals, covered[yn[y0:y1]][:, xn]


def export_textured_mesh(mesh: trimesh.Trimesh, texture: Image.Image, out_dir: str | Path, name: str = "baked") -> Path:
    """Write ``name.obj`` + its MTL + PNG texture into ``out_dir`` (each file atomically; the OBJ last).

    Returns the OBJ's path; ``trimesh.load(path, process=False)`` gives back the UVs and the texture.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    uv = np.asarray(mesh.visual.uv)
    material = trimesh.visual.material.SimpleMaterial(image=texture.convert("RGB"), diffuse=[255, 255, 255, 255],
                                                      ambient=[255, 255, 255, 255])
    baked = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=False,
                            visual=trimesh.visual.TextureVisuals(uv=uv, image=texture.convert("RGB"), material=material))
    text, files = trimesh.exchange.obj.export_obj(baked, include_texture=True, return_texture=True,
                                                  mtl_name=f"{name}.mtl")

    for fname, data in files.items():
        atomic_write_bytes(out / fname, data)
    obj = out / f"{name}.obj"
    atomic_write_bytes(obj, text.encode("utf-8"))
    return obj


def bake_check(
    baked_mesh: trimesh.Trimesh,
    field_fn: Callable,
    K,
    obj2cam: Tensor,
    *,
    aabb: Tensor,
    renderer_kwargs: dict | None = None,
    min_opacity: float = 0.5,
    supersample: int = 1,
) -> dict[str, float]:
    """Render the baked mesh (pyrender, flat/unlit) and the perturbed NeRF from one view and compare them.

    PSNR (dB) over object pixels: pixels the mesh covers by more than half where the NeRF's opacity is at least
    ``min_opacity``; both colours are un-premultiplied by their coverage/opacity. ``supersample``: render the
    mesh as the base field's training views were rendered (``[views] supersample``: the field learned those
    pixel integrals). The goal for a good bake is >= 28 dB.

    Returns ``psnr``, ``mse``, ``max_abs`` (over object pixels), ``pixels`` (how many), ``mask_iou`` (mesh mask
    vs NeRF opacity > ``min_opacity``).
    """
    from codesign.data.synth import render_mesh
    from codesign.geometry.camera import invert_pose
    from codesign.render.renderer import RenderSettings, render_image

    rgb_m, mask, _ = render_mesh(baked_mesh, K, obj2cam, supersample=supersample)
    rgb_m = rgb_m / mask.clamp_min(1e-6)[..., None]  # straight colour (coverage-premultiplied when supersampled)
    kw = {"near": 0.0, "far": 1e3, "n_samples": 128, **(renderer_kwargs or {})}
    dev = _field_device(field_fn)
    c2w = invert_pose(torch.as_tensor(obj2cam, dtype=torch.float32)).to(dev)
    with torch.no_grad():
        out = render_image(field_fn, K, c2w, RenderSettings(aabb=torch.as_tensor(aabb, dtype=torch.float32).to(dev), **kw))
    alpha = out["opacity"].cpu()
    nerf = out["rgb"].cpu() / alpha.clamp_min(1e-6)[..., None]
    nerf_mask = alpha >= min_opacity
    sel = (mask > 0.5) & nerf_mask
    n = int(sel.sum())
    if n == 0:
        raise ValueError("bake_check: the baked mesh and the NeRF share no object pixel in this view; pick a view that sees the object")
    from codesign.evaluation import psnr

    diff = (rgb_m[sel] - nerf[sel].clamp(0, 1)).float()
    mse = float((diff**2).mean())
    union = int(((mask > 0.5) | nerf_mask).sum())
    return {
        "psnr": psnr(rgb_m[sel], nerf[sel].clamp(0, 1)),
        "mse": mse,
        "max_abs": float(diff.abs().max()),
        "pixels": float(n),
        "mask_iou": n / max(union, 1),
    }
