"""Evaluation of pose refinement, as BARF / UP-NeRF do it.

1. **Alignment.** Refined cameras agree with the true ones only up to a similarity of the world frame (the
   field and the cameras can drift together), so the refined camera centres are aligned to the true ones by
   Umeyama / Procrustes (:func:`codesign.geometry.align.align_cameras`) before errors are measured.
2. **Pose errors.** Rotation error: geodesic angle (degrees) between aligned and true orientations;
   translation error: camera-centre distance, reported in units of the object size (the AABB diagonal of the
   object, or any length the caller passes), so "1 %" means 0.01 object sizes.
3. **Where the errors are.** On an object with an axis of (near) symmetry (a can standing on world z) the
   cameras that look along the axis see mostly a ringed lid that looks the same spun, so errors are reported
   split by the cameras' elevation above the object's equator (:func:`elevation_groups`,
   :func:`errors_by_elevation`), with each camera's spin error about the axis (:func:`spin_errors_deg`), and
   against the least error refinement reaches from the true poses (:func:`floor_errors`).
4. **Test-time pose optimisation** (UP-NeRF supplement, "Test-time optimization"): held-out views are
   initialised by mapping their true poses into the refined reconstruction's frame with the inverse of the
   train-set alignment, then each pose alone is optimised photometrically with the field frozen; PSNR is
   measured on the result. This removes the residual misalignment that would otherwise be charged to the
   field's quality.

Example:
    >>> c2w = torch.eye(4).repeat(4, 1, 1); c2w[:, :3, 3] = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
    >>> m = pose_metrics(c2w, c2w, object_size=0.1)
    >>> round(m.rot_mean_deg, 6), round(m.trans_mean, 6)
    (0.0, 0.0)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from codesign.data.types import ViewDataset
from codesign.evaluation import psnr  # the project's one PSNR, re-exported here
from codesign.geometry.align import align_cameras, pose_errors
from codesign.pose.refine import PhotometricSchedule, PoseRefiner, mask_box, optimize_poses_photometric
from codesign.render.renderer import FieldFn, RenderSettings, render_image

__all__ = [
    "aligned_errors",
    "azimuth_difference_deg",
    "elevation_deg",
    "elevation_groups",
    "errors_by_elevation",
    "errors_by_pinned",
    "floor_errors",
    "group_errors",
    "object_axis_error_deg",
    "spin_errors_deg",
    "PoseMetrics",
    "pose_metrics",
    "pose_metrics_modulo_spin",
    "similarity_inverse_apply",
    "init_test_poses",
    "test_time_optimize",
    "psnr",
    "heldout_psnr",
]


@dataclass(frozen=True)
class PoseMetrics:
    """Pose errors after similarity alignment.

    Attributes:
        rot_mean_deg, rot_median_deg: rotation error (degrees).
        trans_mean, trans_median: camera-centre error in units of ``object_size``.
        object_size: the length (metres) translation errors are divided by.
        scale: the alignment's scale factor (1 for a rigid alignment).
    """

    rot_mean_deg: float
    rot_median_deg: float
    trans_mean: float
    trans_median: float
    object_size: float
    scale: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def _metrics(aligned: Tensor, true: Tensor, object_size: float, scale) -> PoseMetrics:
    """Rotation (degrees) and translation (fraction of ``object_size``) errors of aligned vs true cameras."""
    rot, trans = pose_errors(aligned, true)
    trans = trans / float(object_size)
    return PoseMetrics(
        rot_mean_deg=float(rot.mean()),
        rot_median_deg=float(rot.median()),
        trans_mean=float(trans.mean()),
        trans_median=float(trans.median()),
        object_size=float(object_size),
        scale=float(scale),
    )


def pose_metrics(
    c2w_est: Tensor, c2w_true: Tensor, *, object_size: float, with_scale: bool = True
) -> PoseMetrics:
    """Align ``c2w_est`` (N, 4, 4) to ``c2w_true`` and measure rotation / translation errors.

    ``object_size`` (> 0, metres) is the unit of the translation errors (e.g. the AABB diagonal).
    """
    if not object_size > 0:
        raise ValueError(f"pose_metrics: object_size must be > 0, got {object_size}")
    est, true = c2w_est.detach().to(torch.float64), c2w_true.detach().to(torch.float64)
    aligned, (s, _, _) = align_cameras(est, true, with_scale=with_scale)
    return _metrics(aligned, true, object_size, s)


def pose_metrics_modulo_spin(
    c2w_est: Tensor,
    c2w_true: Tensor,
    *,
    object_size: float,
    centre: Tensor,
    axis: Tensor | tuple[float, float, float] = (0.0, 0.0, 1.0),
    with_scale: bool = True,
    spin_iterations: int = 20,
) -> PoseMetrics:
    """Pose errors up to each camera's spin about an object's axis of rotational symmetry.

    For an object that looks (nearly) the same when turned about ``axis`` through ``centre`` (a can about its
    axis), a camera orbited about that axis sees almost the same image, so photometric refinement cannot pin
    that angle per camera. After the similarity alignment of :func:`pose_metrics`, each aligned camera is
    rotated about the axis by the angle that brings its centre's projection (on the plane normal to the axis)
    onto the true one; alignment and spin are alternated ``spin_iterations`` times (the similarity fitted to
    individually spun cameras is off by their mean spin), and the errors are measured then. That fixed point
    is not exact: on six cameras spun by up to 4.6 deg each it leaves ~0.07 deg / 0.1 mm (tests/test_pose.py). Report it beside :func:`pose_metrics`, never instead.

    Args:
        centre: (3,) a point on the axis (world frame of ``c2w_true``); axis: (3,) its direction.
    """
    if not object_size > 0:
        raise ValueError(f"pose_metrics_modulo_spin: object_size must be > 0, got {object_size}")
    est, true = c2w_est.detach().to(torch.float64), c2w_true.detach().to(torch.float64)
    aligned, (s, _, _) = align_cameras(est, true, with_scale=with_scale)
    k = torch.as_tensor(axis, dtype=torch.float64)
    if k.shape != (3,) or float(k.norm()) == 0.0:
        raise ValueError(f"pose_metrics_modulo_spin: axis must be a non-zero (3,) vector, got {tuple(k.shape)}")
    k = k / k.norm()
    p = torch.as_tensor(centre, dtype=torch.float64).reshape(3)
    # Two in-plane axes e1, e2 normal to k; the spin angle is the difference of the centres' polar angles.
    e1 = torch.linalg.cross(k, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    if float(e1.norm()) < 1e-6:
        e1 = torch.linalg.cross(k, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    e1 = e1 / e1.norm()
    e2 = torch.linalg.cross(k, e1)
    K = torch.tensor([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], dtype=torch.float64)

    def despin(c2w: Tensor) -> Tensor:
        a, b = c2w[:, :3, 3] - p, true[:, :3, 3] - p
        theta = torch.atan2(b @ e2, b @ e1) - torch.atan2(a @ e2, a @ e1)
        st, ct = torch.sin(theta)[:, None, None], torch.cos(theta)[:, None, None]
        R = torch.eye(3, dtype=torch.float64) + st * K + (1.0 - ct) * (K @ K)  # Rodrigues about k
        out = c2w.clone()
        out[:, :3, :3] = R @ c2w[:, :3, :3]
        out[:, :3, 3] = (R @ a[..., None])[..., 0] + p
        return out

    # The alignment fitted to spun cameras is itself off by their mean spin (and tilt): alternate the two.
    spun = despin(aligned)
    for _ in range(spin_iterations):
        spun, _ = align_cameras(spun, true, with_scale=with_scale)
        spun = despin(spun)
    return _metrics(spun, true, object_size, s)


def similarity_inverse_apply(c2w: Tensor, s: Tensor | float, R: Tensor, t: Tensor) -> Tensor:
    """Map cameras (N, 4, 4) through the inverse of the similarity ``x -> s R x + t``.

    Centres ``c -> R^T (c - t) / s``, orientations ``R_c -> R^T R_c``: the inverse of what
    :func:`codesign.geometry.align.align_cameras` does to the estimated cameras.
    """
    R = R.to(c2w.dtype)
    t = t.to(c2w.dtype)
    s = float(s)
    out = c2w.clone()
    out[..., :3, :3] = R.transpose(-1, -2) @ c2w[..., :3, :3]
    out[..., :3, 3] = ((c2w[..., :3, 3] - t) @ R) / s
    return out


def init_test_poses(train_est: Tensor, train_true: Tensor, test_true: Tensor, *, with_scale: bool = True) -> Tensor:
    """Initial held-out poses in the refined reconstruction's frame (UP-NeRF's test-time initialisation).

    The similarity that aligns the refined train cameras to their true poses is fitted (Procrustes), and
    its inverse is applied to the true held-out poses.

    Args:
        train_est, train_true: (N, 4, 4) refined and true train poses.
        test_true: (M, 4, 4) true held-out poses.

    Returns:
        (M, 4, 4) in the dtype of ``test_true``.
    """
    _, (s, R, t) = align_cameras(
        train_est.detach().to(torch.float64), train_true.detach().to(torch.float64), with_scale=with_scale
    )
    return similarity_inverse_apply(test_true.to(torch.float64), s, R, t).to(test_true.dtype)


def test_time_optimize(
    field_fn: FieldFn,
    views: ViewDataset,
    init_c2w: Tensor,
    *,
    schedule: PhotometricSchedule = PhotometricSchedule(steps=100, lr_end=1e-4),
    pivot: Tensor | None = None,
    translation_scale: float = 1.0,
    render_kw: dict | None = None,
) -> Tensor:
    """Optimise each held-out pose photometrically against its image with the field frozen.

    With ``views.masks``, rays are drawn only in each mask's box grown by 8 pixels (on object-centric views
    most pixels are background whatever the pose).

    Args:
        views: held-out views (images, intrinsics, background colour, masks if any).
        init_c2w: (M, 4, 4) initial poses (see :func:`init_test_poses`).
        schedule: Adam's steps, learning rates, rays per step and seed
            (:class:`~codesign.pose.refine.PhotometricSchedule`; here 100 steps from 1e-3 to 1e-4 by default).
        pivot, translation_scale: parametrisation of the corrections (see
            :class:`~codesign.pose.refine.PoseRefiner`): e.g. the object centre and the camera distance.
        render_kw: :func:`~codesign.render.renderer.render_rays` keywords (``near``, ``far``, ``aabb``,
            ``n_samples``, ...); ``background`` defaults to the views' background colour.

    Returns:
        (M, 4, 4) refined c2w.
    """
    if init_c2w.shape != (len(views), 4, 4):
        raise ValueError(f"test_time_optimize: init_c2w must be ({len(views)}, 4, 4), got {tuple(init_c2w.shape)}")
    kw = {k: v for k, v in dict(render_kw or {}).items() if k not in ("background", "ndc", "occupancy")}
    bg = torch.tensor(views.background, dtype=init_c2w.dtype)
    boxes = None
    if views.masks is not None:
        # Rays only around the object: on object-centric views most pixels are background whatever the pose.
        boxes = []
        for m in views.masks:
            u0, v0, u1, v1 = mask_box(m, 8)
            b = torch.zeros(m.shape, dtype=init_c2w.dtype)
            b[v0:v1, u0:u1] = 1.0
            boxes.append(b)
    refiner = PoseRefiner(len(views), mode="camera", poses=init_c2w, pivot=pivot, translation_scale=translation_scale)
    res = optimize_poses_photometric(
        field_fn,
        refiner,
        list(views.intrinsics),
        list(views.images),
        masks=boxes,
        backgrounds=bg,
        schedule=schedule,
        render_kw=kw,
    )
    return res.poses


# Its name starts with "test_" (the protocol's name); keep pytest from collecting it where it is imported.
test_time_optimize.__test__ = False  # type: ignore[attr-defined]


@torch.no_grad()
def heldout_psnr(field_fn: FieldFn, views: ViewDataset, c2w: Tensor, *, render_kw: dict) -> list[float]:
    """PSNR of each view rendered at ``c2w`` (N, 4, 4) against its image, over the whole image.

    ``render_kw`` are :func:`~codesign.render.renderer.render_image` keywords (e.g. a
    ``TrainResult.render_kwargs``); the background defaults to the views' colour.
    """
    if c2w.shape != (len(views), 4, 4):
        raise ValueError(f"heldout_psnr: c2w must be ({len(views)}, 4, 4), got {tuple(c2w.shape)}")
    settings = RenderSettings(**{"background": torch.tensor(views.background, dtype=torch.float32), **render_kw})
    out = []
    for i in range(len(views)):
        img = render_image(field_fn, views.intrinsics[i], c2w[i].to(torch.float32), settings)["rgb"]
        out.append(psnr(img, views.images[i].to(img)))
    return out


# --------------------------------------------------------------------------------- where the errors are


def _axis_frame(axis) -> tuple[Tensor, Tensor, Tensor]:
    """A unit ``axis`` (3,) and two unit vectors ``e1``, ``e2`` normal to it with ``e1 x e2 = axis`` (float64)."""
    k = torch.as_tensor(axis, dtype=torch.float64).reshape(-1)
    if k.shape != (3,) or float(k.norm()) == 0.0:
        raise ValueError(f"axis must be a non-zero (3,) vector, got {tuple(k.shape)}")
    k = k / k.norm()
    e1 = torch.linalg.cross(k, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    if float(e1.norm()) < 1e-6:
        e1 = torch.linalg.cross(k, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    e1 = e1 / e1.norm()
    return k, e1, torch.linalg.cross(k, e1)


def elevation_deg(c2w: Tensor, centre: Tensor, axis=(0.0, 0.0, 1.0)) -> Tensor:
    """(N,) each camera's elevation (deg, absolute: 0 on the equator, 90 on the axis) above the plane through
    ``centre`` normal to the object's ``axis`` (a can standing on world z: ``(0, 0, 1)``)."""
    k, _, _ = _axis_frame(axis)
    c = c2w[:, :3, 3].double() - torch.as_tensor(centre).double()
    return torch.rad2deg(torch.asin((c @ k / c.norm(dim=-1)).clamp(-1.0, 1.0))).abs()


def elevation_groups(c2w: Tensor, centre: Tensor, limit: float = 55.0, axis=(0.0, 0.0, 1.0)) -> dict[str, Tensor]:
    """Boolean (N,) selections ``below_<limit>_deg`` and ``above_<limit>_deg`` of the cameras ``c2w`` by their
    :func:`elevation_deg`: above ``limit`` a camera sees mostly the can's lid or base, whose rings look the same
    when it spins about the axis, so that angle is barely pinned there."""
    el = elevation_deg(c2w, centre, axis)
    return {f"below_{limit:g}_deg": el < limit, f"above_{limit:g}_deg": el >= limit}


def azimuth_difference_deg(c2w: Tensor, true: Tensor, centre: Tensor, axis=(0.0, 0.0, 1.0)) -> Tensor:
    """(N,) the azimuth (deg, right-handed about ``axis`` through ``centre``) of each camera centre of ``c2w``
    minus that of ``true``, wrapped to [-180, 180): the spin of the cameras about the object's axis, in the
    frame they are given in (no alignment; :func:`spin_errors_deg` aligns first)."""
    _, e1, e2 = _axis_frame(axis)
    p = torch.as_tensor(centre).double()
    a, b = c2w[:, :3, 3].double() - p, true[:, :3, 3].double() - p
    d = torch.atan2(a @ e2, a @ e1) - torch.atan2(b @ e2, b @ e1)
    return torch.rad2deg(torch.remainder(d + math.pi, 2 * math.pi) - math.pi)


def aligned_errors(c2w: Tensor, true: Tensor, *, with_scale: bool = True) -> tuple[Tensor, Tensor]:
    """(N,) rotation (deg) and centre (in the units of ``true``) errors of ``c2w`` after the similarity alignment
    of all its cameras to ``true`` (:func:`~codesign.geometry.align.align_cameras`), per camera."""
    al, _ = align_cameras(c2w.detach().double(), true.detach().double(), with_scale=with_scale)
    return pose_errors(al, true.detach().double())


def spin_errors_deg(c2w: Tensor, true: Tensor, centre: Tensor, axis=(0.0, 0.0, 1.0)) -> Tensor:
    """(N,) each camera's spin error (deg) about the object's ``axis`` through ``centre`` after the all-camera
    alignment to ``true``: :func:`azimuth_difference_deg` of the aligned cameras."""
    al, _ = align_cameras(c2w.detach().double(), true.detach().double())
    return azimuth_difference_deg(al, true, centre, axis)


def group_errors(rot: Tensor, dist: Tensor, size: float, groups: dict[str, Tensor]) -> dict[str, dict[str, float]]:
    """Per non-empty group (a name and a boolean (N,) selection): its camera count, mean and median rotation
    error (deg) and mean centre error as a fraction of the object's ``size``, from per-camera errors ``rot``,
    ``dist`` (e.g. :func:`aligned_errors`)."""
    if not size > 0:
        raise ValueError(f"group_errors: size must be > 0, got {size}")
    return {name: {"count": int(sel.sum()), "rot_mean_deg": float(rot[sel].mean()),
                   "rot_median_deg": float(rot[sel].median()), "trans_mean": float(dist[sel].mean()) / size}
            for name, sel in groups.items() if sel.any()}


def errors_by_elevation(c2w: Tensor, true: Tensor, centre: Tensor, size: float, limit: float = 55.0,
                        axis=(0.0, 0.0, 1.0)) -> dict[str, dict[str, float]]:
    """:func:`group_errors` of the errors after the all-camera alignment, split by each *true* camera's
    elevation (:func:`elevation_groups`)."""
    rot, dist = aligned_errors(c2w, true)
    return group_errors(rot, dist, size, elevation_groups(true, centre, limit, axis))


def floor_errors(settled: Tensor, true: Tensor, centre: Tensor, size: float, limit: float = 55.0,
                 axis=(0.0, 0.0, 1.0)) -> dict[str, dict[str, float]]:
    """Errors of cameras refined from their *true* poses against fields fixed to the true frame (fields trained
    at the true poses on other cameras), measured in that frame without alignment: for ``all`` the cameras and
    below / above ``limit`` deg elevation, :func:`group_errors` plus the mean absolute spin about the axis
    (``spin_abs_mean_deg``). A refinement that starts from noisy poses and scores each camera against a field
    that has not seen it has no more to go on than this: it is the least error the images let it reach (it
    can only get lucky on cameras whose spin the image leaves open)."""
    rot, dist = pose_errors(settled.detach().double(), true.detach().double())
    spin = azimuth_difference_deg(settled, true, centre, axis)
    groups = {"all": torch.ones(true.shape[0], dtype=torch.bool), **elevation_groups(true, centre, limit, axis)}
    out = group_errors(rot, dist, size, groups)
    for name, sel in groups.items():
        if sel.any():
            out[name]["spin_abs_mean_deg"] = float(spin[sel].abs().mean())
    return out


def errors_by_pinned(std: Tensor, c2w: Tensor, true: Tensor, size: float, limit: float) -> dict:
    """The errors of ``c2w`` (after the all-camera alignment to ``true``) over the cameras whose rotation standard
    deviation ``std`` (N,) (deg, e.g. :meth:`~codesign.pose.gauss_newton.PoseInformation.rotation_std_deg`) is at
    most ``limit`` (``pinned``) and over the rest (``not_pinned``), and the Spearman rank correlation of ``std``
    with the rotation error: does the bound flag the cameras that end up wrong?"""
    from scipy.stats import spearmanr

    rot, dist = aligned_errors(c2w, true)
    pinned = std <= limit
    return {"pinned_deg": limit, "spearman_std_vs_rot_error": float(spearmanr(std.numpy(), rot.numpy())[0]),
            **group_errors(rot, dist, size, {"pinned": pinned, "not_pinned": ~pinned})}


def object_axis_error_deg(T: Tensor, T_true: Tensor) -> float:
    """Angle (deg) between the object's z axis (a can's axis of symmetry) in two object-to-camera poses (4, 4):
    the tilt error of an object pose, blind to its spin about that axis."""
    z, z_true = T[:3, 2].double(), T_true[:3, 2].double()
    return math.degrees(math.acos(max(-1.0, min(1.0, float(z @ z_true / (z.norm() * z_true.norm()))))))
