"""The cross-check: does the baked texture change still help the estimator when the object is rendered physically?

:func:`crosscheck` renders the mesh with the texture before and after the change, for every frame and named
light (:mod:`codesign.crosscheck.mitsuba`), composites each render over the frame's background photo with the
rendered alpha (``rgb * alpha + background * (1 - alpha)``, sRGB, as the NeRF composites), runs the frozen
estimator and scores ``prob > 0.5`` against the frame's ground-truth mask by IoU.  Before and after share their
Monte Carlo seeds (common random numbers), so their difference is not blurred by render noise.

Metric keys (floats):

* ``crosscheck.<light>.before.iou``, ``crosscheck.<light>.after.iou``: mean IoU over the frames;
* ``crosscheck.<light>.{before,after}.{success_rate,mean_prob}``: the task's success criterion and soft score
  (:func:`codesign.metrics.task_scores`; for a plain callable returning probability maps, IoU ≥ 0.5 and the
  mean probability inside the mask);
* ``crosscheck.<light>.gain`` = after - before; ``crosscheck.mean.{before.iou,after.iou,gain}`` over the lights;
* with ``nerf_gain`` given: ``crosscheck.<light>.transfer_ratio`` and ``crosscheck.transfer_ratio``
  (:func:`transfer_ratio`).

Transfer ratio (how much of the gain seen through the NeRF renders survives physically based rendering):

    ratio_l = (IoU_after - IoU_before)_mitsuba, light l  /  (IoU_after - IoU_before)_nerf
    transfer_ratio = mean over lights l of ratio_l

1 means the gain transfers fully, 0 that it vanishes, < 0 that it reverses; NaN when the NeRF gain is 0
(nothing to transfer).

:func:`fidelity` checks the renderer itself: a Mitsuba render of the original mesh under the training light
(``"uniform"``) against a reference render of the same view (pyrender's flat render, or the base NeRF): mask IoU
and PSNR over the pixels both call object.

Example:
    >>> transfer_ratio({"uniform": 0.2, "key_warm": 0.1}, 0.4)["mean"]
    0.375
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from torch import Tensor

from codesign.crosscheck.mitsuba import LIGHTS, mitsuba_scene, render, texture_array
from codesign.data.types import Frame
from codesign.evaluation import psnr
from codesign.io import atomic_write_bytes, encode_png
from codesign.metrics import iou as metrics_iou
from codesign.progress import bar

__all__ = ["mask_iou", "composite", "CrosscheckRenders", "crosscheck", "transfer_ratio", "fidelity"]


def mask_iou(prob: Tensor, mask: Tensor, threshold: float = 0.5) -> float:
    """IoU of ``prob > threshold`` with ``mask > 0.5`` (both (H, W)); 1.0 when both are empty
    (:func:`codesign.metrics.iou` of one image)."""
    if prob.shape != mask.shape:
        raise ValueError(f"prob {tuple(prob.shape)} and mask {tuple(mask.shape)} must have the same shape")
    p = prob.detach().to(torch.float64)
    return float(metrics_iou(p[None], mask.detach().to(p)[None], threshold)[0])


def composite(rgb: Tensor, alpha: Tensor, background: Tensor) -> Tensor:
    """Straight sRGB colour (H, W, 3) with alpha (H, W) over an sRGB background (H, W, 3) -> (H, W, 3)."""
    if rgb.shape != background.shape or alpha.shape != rgb.shape[:-1]:
        raise ValueError(
            f"rgb {tuple(rgb.shape)}, alpha {tuple(alpha.shape)} and background {tuple(background.shape)} must agree (H, W, 3)/(H, W)"
        )
    a = alpha[..., None].to(rgb)
    return rgb * a + background.to(rgb) * (1.0 - a)


def transfer_ratio(mitsuba_gain: Mapping[str, float] | float, nerf_gain: Mapping[str, float] | float) -> dict[str, float]:
    """Per-light ``mitsuba_gain[l] / nerf_gain`` and their mean (key ``"mean"``); see the module docs.

    ``nerf_gain`` is one number (the NeRF renders only the training light) or one per light.  A ratio is NaN
    where the NeRF gain is 0.
    """
    gains = {"all": float(mitsuba_gain)} if not isinstance(mitsuba_gain, Mapping) else {k: float(v) for k, v in mitsuba_gain.items()}
    if not gains:
        raise ValueError("mitsuba_gain is empty: give one gain per light")
    out: dict[str, float] = {}
    for light, g in gains.items():
        n = float(nerf_gain[light]) if isinstance(nerf_gain, Mapping) else float(nerf_gain)
        out[light] = g / n if n != 0.0 else math.nan
    out["mean"] = float(np.mean([out[k] for k in gains]))
    return out


def fidelity(mitsuba_rgb: Tensor, mitsuba_alpha: Tensor, ref_rgb: Tensor, ref_mask: Tensor) -> dict[str, float]:
    """How closely a Mitsuba render matches a reference render of the same view.

    Args:
        mitsuba_rgb, mitsuba_alpha: (H, W, 3) sRGB and (H, W) alpha from :func:`~codesign.crosscheck.mitsuba.render`.
        ref_rgb, ref_mask: the reference's (H, W, 3) sRGB and (H, W) mask.

    Returns:
        ``mask_iou`` (alpha > 0.5 vs mask > 0.5), ``psnr`` in dB over the pixels inside both masks
        (:func:`codesign.evaluation.psnr`: peak 1, 100 dB for identical colours), and ``pixels`` (how many pixels
        that PSNR averages).
    """
    if mitsuba_rgb.shape != ref_rgb.shape or mitsuba_alpha.shape != ref_mask.shape or mitsuba_rgb.shape[:-1] != ref_mask.shape:
        raise ValueError(
            f"shapes disagree: mitsuba rgb {tuple(mitsuba_rgb.shape)}, alpha {tuple(mitsuba_alpha.shape)}, "
            f"ref rgb {tuple(ref_rgb.shape)}, mask {tuple(ref_mask.shape)}"
        )
    iou = mask_iou(mitsuba_alpha, ref_mask)
    both = (mitsuba_alpha > 0.5) & (ref_mask > 0.5)
    n = int(both.sum())
    if n == 0:
        return {"mask_iou": iou, "psnr": math.nan, "pixels": 0}
    return {"mask_iou": iou, "psnr": psnr(mitsuba_rgb, ref_rgb, both), "pixels": n}


def _estimate(estimator: Callable[[Tensor], Tensor], images: list[Tensor], masks: list[Tensor],
              silhouettes: list[Tensor] | None = None) -> tuple[list[Tensor], dict[str, list[float]]]:
    """Estimator on (H, W, 3) images, one batch per image size → (an (H, W) picture of each output,
    per-frame ``iou`` / ``success`` / ``mean_prob``). Estimators with ``predict`` are scored by their task
    (:func:`codesign.metrics.task_scores`); a plain callable must return (B, H, W) probabilities (scored by
    :func:`mask_iou`)."""
    from codesign.metrics import SUCCESS_IOU, mean_prob_inside, output_image, task_scores

    pics: list[Tensor | None] = [None] * len(images)
    scores = {k: [0.0] * len(images) for k in ("iou", "success", "mean_prob")}
    sizes = sorted({tuple(im.shape) for im in images})
    with torch.no_grad():
        for size in sizes:
            idx = [i for i, im in enumerate(images) if tuple(im.shape) == size]
            x = torch.stack([images[i].permute(2, 0, 1) for i in idx])
            m = torch.stack([masks[i].float() for i in idx])
            if hasattr(estimator, "predict"):
                if getattr(estimator, "crops", False):
                    from codesign.objectives import boxes_from_masks

                    sil = torch.stack([silhouettes[i].float() for i in idx]) if silhouettes is not None else m
                    out = estimator.predict(x, boxes=boxes_from_masks(sil)[0].to(x))
                else:
                    out = estimator.predict(x)
                sc = task_scores(out, m.to(out.prob.device))
                for j, i in enumerate(idx):
                    pics[i] = output_image(out, j, size[0], size[1]).cpu()
                    for k in scores:
                        scores[k][i] = float(sc[k][j])
                continue
            prob = estimator(x)
            if prob.shape != (len(idx), size[0], size[1]):
                raise ValueError(f"estimator must return (B, H, W) = {(len(idx), size[0], size[1])} probabilities, got {tuple(prob.shape)}")
            inside = mean_prob_inside(prob.float(), m.to(prob.device))
            for j, i in enumerate(idx):
                pics[i] = prob[j].detach().float()
                scores["iou"][i] = float(mask_iou(pics[i], masks[i].detach().to(prob.device)))
                scores["success"][i] = float(scores["iou"][i] >= SUCCESS_IOU)
                scores["mean_prob"][i] = float(inside[j])
    return pics, scores  # type: ignore[return-value]


def _safe_name(name: str, index: int) -> str:
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") if name else ""
    return f"{index:03d}" + (f"_{stem}" if stem else "")


_MAX_TEXTURE_SIZE = 2048
"""Longest texture edge :func:`crosscheck` hands to Mitsuba (larger textures are area-downsampled)."""


@dataclass(frozen=True)
class CrosscheckRenders:
    """The Mitsuba renders of :func:`crosscheck`: under which lights, how many samples, their seed, where saved."""

    lights: Sequence[str] = ("uniform", "key_warm", "two_lights_cool")
    """Named lights of :mod:`codesign.crosscheck.mitsuba`."""
    spp: int = 16
    """Mitsuba samples per pixel."""
    seed: int = 0
    """The Monte Carlo seed of frame ``i``'s renders is ``seed + i`` (shared by before and after)."""
    out_dir: str | Path | None = None
    """When given, ``<out_dir>/<light>/<frame>_{before,after}.png`` (composites) and ``..._{before,after}_prob.png``
    (estimator output) are written."""


def crosscheck(
    frames: Sequence[Frame],
    mesh: trimesh.Trimesh,
    texture_before,
    texture_after,
    estimator: Callable[[Tensor], Tensor],
    *,
    renders: CrosscheckRenders = CrosscheckRenders(),
    nerf_gain: Mapping[str, float] | float | None = None,
    progress: bool = False,
) -> dict[str, float]:
    """Render before/after textures for every frame and light, composite, run the estimator, score IoU
    (:func:`mask_iou`, threshold 0.5). Textures reach Mitsuba at most 2048 texels on their longest edge.

    Args:
        frames: scene frames (background, K, obj2cam, GT mask).
        mesh: the UV-mapped mesh (object frame).
        texture_before, texture_after: sRGB textures (PIL / (H, W, 3|4) uint8 or float [0, 1] array/tensor).
        estimator: frozen callable (B, 3, H, W) sRGB [0, 1] -> (B, H, W) probability (run under no_grad).
        renders: lights, samples per pixel, seed, and where the images go (:class:`CrosscheckRenders`).
        nerf_gain: the IoU gain measured through the NeRF composites; adds the transfer ratios.
        progress: a progress bar over the renders (frames x lights x before/after) on stderr.

    Returns:
        The metrics of the module docs.
    """
    lights, spp, seed, out_dir = renders.lights, renders.spp, renders.seed, renders.out_dir
    if len(frames) == 0:
        raise ValueError("frames is empty: crosscheck needs at least one scene frame")
    bad = [l for l in lights if l not in LIGHTS]
    if bad or not lights:
        raise ValueError(f"unknown or no lights {list(lights)}; choose from {LIGHTS}")
    for i, f in enumerate(frames):
        hw = (f.K.height, f.K.width)
        if tuple(f.background.shape) != (*hw, 3) or tuple(f.mask.shape) != hw:
            raise ValueError(
                f"frame {i} ({f.name!r}): background {tuple(f.background.shape)} and mask {tuple(f.mask.shape)} must be {hw} (+3) like its K"
            )
    textures = {
        "before": texture_array(texture_before, max_size=_MAX_TEXTURE_SIZE),
        "after": texture_array(texture_after, max_size=_MAX_TEXTURE_SIZE),
    }
    out = Path(out_dir) if out_dir is not None else None
    metrics: dict[str, float] = {}
    shown = bar(desc="Mitsuba cross-check", total=len(lights) * len(textures) * len(frames), unit="render", enabled=progress)
    for light in lights:
        for version, tex in textures.items():
            comps = []
            for i, f in enumerate(frames):
                scene = mitsuba_scene(mesh, tex, f.K, f.obj2cam, light=light, spp=spp, max_texture_size=None)
                rgb, alpha = render(scene, seed=seed + i)
                shown.update()
                bg = f.background.detach().to(torch.float32)
                comps.append(composite(rgb.to(bg.device), alpha.to(bg.device), bg))
            probs, sc = _estimate(estimator, comps, [f.task_target.detach() for f in frames],
                                  [f.mask.detach() for f in frames])
            metrics[f"crosscheck.{light}.{version}.iou"] = float(np.mean(sc["iou"]))
            metrics[f"crosscheck.{light}.{version}.success_rate"] = float(np.mean(sc["success"]))
            metrics[f"crosscheck.{light}.{version}.mean_prob"] = float(np.mean(sc["mean_prob"]))
            if out is not None:
                for i, (f, c, p) in enumerate(zip(frames, comps, probs)):
                    stem = _safe_name(f.name, i)
                    atomic_write_bytes(out / light / f"{stem}_{version}.png", encode_png(c))
                    atomic_write_bytes(out / light / f"{stem}_{version}_prob.png", encode_png(p[..., None].expand(*p.shape, 3)))
        metrics[f"crosscheck.{light}.gain"] = metrics[f"crosscheck.{light}.after.iou"] - metrics[f"crosscheck.{light}.before.iou"]
    shown.close()
    for key in ("before.iou", "after.iou", "gain", "before.success_rate", "after.success_rate"):
        metrics[f"crosscheck.mean.{key}"] = float(np.mean([metrics[f"crosscheck.{l}.{key}"] for l in lights]))
    if nerf_gain is not None:
        ratios = transfer_ratio({l: metrics[f"crosscheck.{l}.gain"] for l in lights}, nerf_gain)
        for l in lights:
            metrics[f"crosscheck.{l}.transfer_ratio"] = ratios[l]
        metrics["crosscheck.transfer_ratio"] = ratios["mean"]
    return metrics
