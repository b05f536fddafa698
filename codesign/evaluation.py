"""Evaluation of a trained field on held-out views: PSNR/SSIM/LPIPS, orbit and camera-path videos
(:func:`orbit_poses`, :func:`camera_path`, :func:`write_orbit_gif`), super-resolution study.

Metrics (images sRGB in [0, 1], rendered over the dataset's background colour):

* ``psnr_object``: PSNR over the pixels inside the held-out ground-truth mask dilated by ``mask_dilate`` px
  (the whole image when the dataset has no masks), the figure the base field is judged by;
* ``psnr_full``: PSNR over the whole image on the dataset's background;
* ``ssim``: :func:`kornia.metrics.ssim` (11 px Gaussian window) averaged over the image;
* ``lpips``: AlexNet LPIPS when the ``lpips`` package *and* its weights (its ``alex.pth`` and torchvision's
  AlexNet checkpoint in the torch hub cache) are already on disk, else ``None`` with ``lpips_message`` saying
  what is missing. Nothing is ever downloaded.

The super-resolution protocol follows seed 003: train on low-resolution views, render the held-out views at
``factor``× the resolution, and compare per image against nearest / bilinear / bicubic upsampling of the
low-resolution images of the same views (the thesis upsamples the low-resolution ground truth;
``baseline_source="render_lowres"`` upsamples the field's own low-resolution renders instead), with a
Wilcoxon signed-rank test (:func:`scipy.stats.wilcoxon`) of the field against each baseline per metric.

Example:
    >>> # res = evaluate_views(field, heldout, **train_result.render_kwargs)
    >>> # res["mean"]["psnr_object"]
"""

from __future__ import annotations

import importlib.util
import io
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal, Sequence, assert_never

import torch
import torch.nn.functional as F
from torch import Tensor

from codesign.data.types import ViewDataset
from codesign.geometry.camera import Intrinsics
from codesign.io import atomic_write_bytes
from codesign.render.renderer import FieldFn, RenderSettings, render_image

__all__ = [
    "psnr",
    "PSNR_MAX",
    "ssim",
    "lpips_available",
    "evaluate_views",
    "orbit_poses",
    "camera_path",
    "write_orbit_gif",
    "write_path_video",
    "downsample_views",
    "SuperResResult",
    "super_resolution_study",
]

PSNR_MAX = 100.0
"""PSNR of identical images (+inf) is reported as this (an MSE floor of 1e-10), so means and tables stay finite."""
_ALEX_HUB = "alexnet-owt-7be5be79.pth"


def psnr(pred: Tensor, gt: Tensor, mask: Tensor | None = None) -> float:
    """PSNR (dB, peak 1) of images (..., 3) in [0, 1], optionally over the pixels where ``mask`` (...) > 0.5
    (or is True): the project's one PSNR (base-field evaluation, pose evaluation, bake and Mitsuba checks).

    :func:`kornia.metrics.psnr` on float64 values, not clipped; identical images give :data:`PSNR_MAX` (100 dB);
    a mask that selects no pixel raises ``ValueError``.
    """
    import kornia

    if pred.shape != gt.shape:
        raise ValueError(f"psnr: prediction {tuple(pred.shape)} and ground truth {tuple(gt.shape)} differ in shape")
    a = pred.detach().to(torch.float64)
    b = gt.detach().to(device=a.device, dtype=torch.float64)
    if mask is not None:
        sel = mask.to(a.device)
        sel = sel if sel.dtype == torch.bool else sel > 0.5
        if sel.shape != a.shape[:-1]:
            raise ValueError(f"psnr: mask {tuple(mask.shape)} must be the images' {tuple(a.shape[:-1])}")
        if not bool(sel.any()):
            raise ValueError("psnr: the mask selects no pixel")
        a, b = a[sel], b[sel]
    return min(float(kornia.metrics.psnr(a, b, 1.0)), PSNR_MAX)


def ssim(pred: Tensor, gt: Tensor, window_size: int = 11) -> float:
    """Mean SSIM of (H, W, 3) images in [0, 1] (kornia)."""
    import kornia

    a = pred.float().permute(2, 0, 1)[None].clamp(0, 1)
    b = gt.float().permute(2, 0, 1)[None].clamp(0, 1)
    window = min(window_size, (min(a.shape[-2:]) // 2) * 2 - 1)
    return float(kornia.metrics.ssim(a, b, window_size=max(window, 3)).mean())


def lpips_available() -> tuple[bool, str]:
    """Whether LPIPS (AlexNet) can run from local files only, and why not."""
    spec = importlib.util.find_spec("lpips")
    if spec is None or spec.origin is None:
        return False, "LPIPS not computed: the 'lpips' package is not installed (pip install lpips)"
    weights = Path(spec.origin).parent / "weights" / "v0.1" / "alex.pth"
    if not weights.is_file():
        return False, f"LPIPS not computed: linear-layer weights {weights} are missing"
    hub = Path(torch.hub.get_dir()) / "checkpoints" / _ALEX_HUB
    if not hub.is_file():
        return False, f"LPIPS not computed: torchvision AlexNet weights {hub} are missing (no download is attempted)"
    return True, "LPIPS (AlexNet, v0.1) from local weights"


_LPIPS_MODEL: list[Any] = []


def _lpips(pred: Tensor, gt: Tensor) -> float:
    if not _LPIPS_MODEL:
        import lpips  # only reached when lpips_available() found every file locally

        _LPIPS_MODEL.append(lpips.LPIPS(net="alex", verbose=False).eval())
    model = _LPIPS_MODEL[0]
    a = pred.float().permute(2, 0, 1)[None] * 2 - 1
    b = gt.float().permute(2, 0, 1)[None] * 2 - 1
    with torch.no_grad():
        return float(model(a, b).mean())


def _dilate(mask: Tensor, px: int) -> Tensor:
    if px <= 0:
        return mask
    return F.max_pool2d(mask.float()[None, None], kernel_size=2 * px + 1, stride=1, padding=px)[0, 0]


def _mean(vals: Sequence[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return float(sum(v) / len(v)) if v else None


@torch.no_grad()
def evaluate_views(
    field: FieldFn,
    dataset: ViewDataset,
    *,
    mask_dilate: int = 2,
    use_lpips: bool = True,
    return_images: bool = False,
    chunk: int = 2**14,
    supersample: int = 1,
    **render_kwargs: Any,
) -> dict[str, Any]:
    """Render every view of ``dataset`` and score it (see module doc).

    ``supersample=S`` renders each pixel as the mean of S x S stratified rays (its box-filtered area
    integral, :func:`~codesign.render.renderer.render_image`): for a field trained at a finer footprint than
    these views'. A field trained on views like these already holds their pixel integrals: keep 1.

    ``render_kwargs`` are :class:`RenderSettings` keywords (``near``, ``far``, ``aabb``, ``n_samples``, ``occupancy``,
    ``ndc``, ... — :attr:`codesign.optim.train.TrainResult.render_kwargs` has them); ``background`` defaults
    to the dataset's colour.

    Returns:
        ``{"per_view": [{name, psnr_object, psnr_full, ssim, lpips}], "mean": {...}, "lpips_message": str}``
        and ``"images"`` (N, H, W, 3) when ``return_images``.
    """
    if len(dataset) == 0:
        raise ValueError("evaluate_views: the held-out dataset has no views")
    settings = RenderSettings(**{"background": torch.tensor(dataset.background, dtype=torch.float32), **render_kwargs})
    can_lpips, msg = lpips_available() if use_lpips else (False, "LPIPS not requested")
    per_view, images = [], []
    for i in range(len(dataset)):
        out = render_image(field, dataset.intrinsics[i], dataset.c2w[i], settings, chunk=chunk, supersample=supersample)
        pred = out["rgb"].float().clamp(0, 1).cpu()
        gt = dataset.images[i].float()
        mask = _dilate(dataset.masks[i], mask_dilate) if dataset.masks is not None else None
        per_view.append({
            "name": dataset.names[i] if dataset.names else f"view_{i:03d}",
            "psnr_object": psnr(pred, gt, mask) if mask is not None and bool((mask > 0.5).any()) else psnr(pred, gt),
            "psnr_full": psnr(pred, gt),
            "ssim": ssim(pred, gt),
            "lpips": _lpips(pred, gt) if can_lpips else None,
        })
        if return_images:
            images.append(pred)
    keys = ("psnr_object", "psnr_full", "ssim", "lpips")
    res: dict[str, Any] = {
        "per_view": per_view,
        "mean": {k: _mean([v[k] for v in per_view]) for k in keys},
        "lpips_message": msg,
    }
    if return_images:
        res["images"] = torch.stack(images)
    return res


def orbit_poses(
    center: Sequence[float] | Tensor, radius: float, n_frames: int = 36, elevation_deg: float = 20.0
) -> Tensor:
    """Camera-to-world poses (n, 4, 4) circling ``center`` about +z at ``radius``, looking at the centre."""
    if n_frames < 1 or radius <= 0:
        raise ValueError(f"orbit_poses: need n_frames >= 1 and radius > 0, got {n_frames}, {radius}")
    c = torch.as_tensor(center, dtype=torch.float32)
    el = math.radians(elevation_deg)
    poses = []
    for k in range(n_frames):
        az = 2 * math.pi * k / n_frames
        eye = c + radius * torch.tensor([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        back = (eye - c) / (eye - c).norm()  # camera +z points away from what it looks at (OpenGL)
        up = torch.tensor([0.0, 0.0, 1.0])
        right = torch.linalg.cross(up, back)
        right = right / right.norm()
        cam_up = torch.linalg.cross(back, right)
        T = torch.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, cam_up, back, eye
        poses.append(T)
    return torch.stack(poses)


def camera_path(c2w: Tensor, n_frames: int = 32, n_keys: int = 8, look_at: Tensor | None = None) -> Tensor:
    """A smooth closed camera path (n_frames, 4, 4) through a capture's cameras (c2w (N, 4, 4), OpenGL), for
    the path video of a real capture (whose up axis and orbit are unknown, unlike :func:`orbit_poses`).

    The cameras are chained by nearest neighbour from the first; ``n_keys`` of them, evenly spaced along the
    chain, are the key poses; the centres follow a periodic cubic spline through them (chord-length
    parameter) and the rotations a rotation spline (:class:`scipy.spatial.transform.RotationSpline`), so the
    path passes through every key camera with continuous velocity and angular velocity, and closes.
    ``look_at`` (3,): every frame is then turned to look at that point (an object capture's centre), keeping
    the interpolated camera's up direction as near as it can.
    """
    import numpy as np
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, RotationSpline

    if n_frames < 1:
        raise ValueError(f"camera_path: n_frames must be >= 1, got {n_frames}")
    T = c2w.detach().cpu().double().numpy()
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise ValueError(f"camera_path: c2w must be (N, 4, 4) with N >= 1, got {tuple(c2w.shape)}")
    if len(T) == 1:
        return torch.from_numpy(np.repeat(T, n_frames, axis=0)).float()
    centres = T[:, :3, 3]
    order, left = [0], set(range(1, len(T)))
    while left:  # nearest-neighbour chain, so an unordered photo set still gives a short path
        last = centres[order[-1]]
        nxt = min(left, key=lambda i: float(np.sum((centres[i] - last) ** 2)))
        order.append(nxt)
        left.remove(nxt)
    keys = [order[i] for i in np.unique(np.linspace(0, len(order) - 1, min(n_keys, len(order))).round().astype(int))]
    keys = keys + keys[:1]  # closed loop
    pts = centres[keys]
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    seg = np.maximum(seg, 1e-6 * max(float(seg.max()), 1e-12))  # coincident key cameras: still increasing
    t = np.concatenate([[0.0], np.cumsum(seg)])
    rots = Rotation.from_matrix(T[keys, :3, :3])
    pos_spline = CubicSpline(t, pts, bc_type="periodic") if len(keys) > 3 else None
    s = np.linspace(0.0, t[-1], n_frames, endpoint=False)
    pos = pos_spline(s) if pos_spline is not None else np.stack([np.interp(s, t, pts[:, k]) for k in range(3)], -1)
    R = RotationSpline(t, rots)(s).as_matrix()
    if look_at is not None:
        target = np.asarray(torch.as_tensor(look_at).detach().cpu().double().reshape(3))
        back = pos - target  # OpenGL: the camera looks down -z, so +z points from the target to the camera
        back /= np.maximum(np.linalg.norm(back, axis=1, keepdims=True), 1e-12)
        right = np.cross(R[:, :, 1], back)
        ok = np.linalg.norm(right, axis=1) > 1e-6  # up along the viewing axis: keep the spline's rotation
        right[ok] /= np.linalg.norm(right[ok], axis=1, keepdims=True)
        up = np.cross(back, right)
        R = np.where(ok[:, None, None], np.stack([right, up, back], axis=-1), R)
    out = np.tile(np.eye(4), (n_frames, 1, 1))
    out[:, :3, :3], out[:, :3, 3] = R, pos
    return torch.from_numpy(out).float()


@torch.no_grad()
def write_orbit_gif(
    field: FieldFn,
    K: Intrinsics,
    poses: Tensor,
    path: str | Path,
    *,
    fps: float = 12.0,
    **render_kwargs: Any,
) -> Path:
    """Render ``poses`` (n, 4, 4) and write an animated GIF atomically; returns the path."""
    from PIL import Image

    frames, settings = [], RenderSettings(**render_kwargs)
    for c2w in poses:
        rgb = render_image(field, K, c2w, settings)["rgb"].clamp(0, 1)
        frames.append(Image.fromarray((rgb.cpu().numpy() * 255 + 0.5).astype("uint8")))
    if not frames:
        raise ValueError("write_orbit_gif: no poses given")
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return atomic_write_bytes(path, buf.getvalue())


def write_path_video(field: FieldFn, views: ViewDataset, scene_box: Tensor, path: str | Path, n_frames: int = 32,
                     **render_kwargs: Any) -> Path:
    """A capture's path video: :func:`camera_path` through ``views``' cameras (a real capture's up axis is
    unknown), every frame aimed at ``scene_box``'s centre unless the views are forward-facing (NDC), rendered
    at the first view's intrinsics to an animated GIF (:func:`write_orbit_gif`)."""
    look_at = None if views.ndc else scene_box.mean(dim=0)
    return write_orbit_gif(field, views.intrinsics[0], camera_path(views.c2w, n_frames, look_at=look_at), path,
                           **render_kwargs)


def downsample_views(dataset: ViewDataset, factor: int) -> ViewDataset:
    """The same views at 1/``factor`` resolution (area averaging; masks averaged; depths dropped)."""
    if factor < 1 or dataset.images.shape[1] % factor or dataset.images.shape[2] % factor:
        raise ValueError(f"downsample_views: factor {factor} must divide the image size {tuple(dataset.images.shape[1:3])}")
    imgs = F.avg_pool2d(dataset.images.permute(0, 3, 1, 2), factor).permute(0, 2, 3, 1).contiguous()
    masks = None if dataset.masks is None else F.avg_pool2d(dataset.masks[:, None], factor)[:, 0]
    return replace(
        dataset, images=imgs, masks=masks, depths=None, intrinsics=[K.scaled(1.0 / factor) for K in dataset.intrinsics]
    )


@dataclass
class SuperResResult:
    """Per-image metrics per method, their means, Wilcoxon p-values (field vs each baseline), a Markdown table."""

    per_image: dict[str, dict[str, list[float | None]]]
    mean: dict[str, dict[str, float | None]]
    p_values: dict[str, dict[str, float | None]]
    table: str
    lpips_message: str


def _upsample(img: Tensor, size: tuple[int, int], mode: str) -> Tensor:
    x = img.permute(2, 0, 1)[None].float()
    kw = {} if mode == "nearest" else {"align_corners": False}
    return F.interpolate(x, size=size, mode=mode, **kw)[0].permute(1, 2, 0).clamp(0, 1)


def _wilcoxon(a: list[float | None], b: list[float | None]) -> float | None:
    from scipy.stats import wilcoxon

    pairs = [(x, y) for x, y in zip(a, b) if x is not None and y is not None]
    if len(pairs) < 2 or all(x == y for x, y in pairs):
        return None
    return float(wilcoxon([p[0] for p in pairs], [p[1] for p in pairs]).pvalue)


@torch.no_grad()
def super_resolution_study(
    field: FieldFn,
    heldout_hr: ViewDataset,
    *,
    factor: int = 4,
    baseline_source: Literal["gt_lowres", "render_lowres"] = "gt_lowres",
    use_lpips: bool = True,
    **render_kwargs: Any,
) -> SuperResResult:
    """Seed 003's protocol on held-out high-resolution views (the field was trained on 1/``factor`` views)."""
    lr_views = downsample_views(heldout_hr, factor)
    settings = RenderSettings(**{"background": torch.tensor(heldout_hr.background, dtype=torch.float32), **render_kwargs})
    can_lpips, msg = lpips_available() if use_lpips else (False, "LPIPS not requested")
    methods = ("field", "nearest", "bilinear", "bicubic")
    metrics = ("psnr", "ssim", "lpips")
    per: dict[str, dict[str, list[float | None]]] = {m: {k: [] for k in metrics} for m in methods}
    for i in range(len(heldout_hr)):
        gt = heldout_hr.images[i].float()
        size = (gt.shape[0], gt.shape[1])
        preds = {"field": render_image(field, heldout_hr.intrinsics[i], heldout_hr.c2w[i], settings)["rgb"].clamp(0, 1).cpu()}
        if baseline_source == "gt_lowres":
            low = lr_views.images[i]
        elif baseline_source == "render_lowres":
            low = render_image(field, lr_views.intrinsics[i], lr_views.c2w[i], settings)["rgb"].clamp(0, 1).cpu()
        else:
            assert_never(baseline_source)
        for mode in ("nearest", "bilinear", "bicubic"):
            preds[mode] = _upsample(low, size, mode)
        for m, p in preds.items():
            per[m]["psnr"].append(psnr(p, gt))
            per[m]["ssim"].append(ssim(p, gt))
            per[m]["lpips"].append(_lpips(p, gt) if can_lpips else None)
    mean = {m: {k: _mean(per[m][k]) for k in metrics} for m in methods}
    pv = {m: {k: _wilcoxon(per["field"][k], per[m][k]) for k in metrics} for m in methods if m != "field"}
    fmt = lambda v, nd: "n/a" if v is None else f"{v:.{nd}f}"  # noqa: E731
    lines = [
        f"Super-resolution x{factor}: {len(heldout_hr)} held-out views, baselines upsample {baseline_source}; "
        "p: Wilcoxon signed-rank, field vs method.",
        "",
        "| method | PSNR ↑ | SSIM ↑ | LPIPS ↓ | p PSNR | p SSIM | p LPIPS |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in methods:
        p = pv.get(m, {})
        lines.append(
            f"| {m} | {fmt(mean[m]['psnr'], 2)} | {fmt(mean[m]['ssim'], 4)} | {fmt(mean[m]['lpips'], 4)} | "
            f"{fmt(p.get('psnr'), 4) if m != 'field' else '—'} | {fmt(p.get('ssim'), 4) if m != 'field' else '—'} | "
            f"{fmt(p.get('lpips'), 4) if m != 'field' else '—'} |"
        )
    if not can_lpips:
        lines += ["", msg]
    return SuperResResult(per_image=per, mean=mean, p_values=pv, table="\n".join(lines) + "\n", lpips_message=msg)
