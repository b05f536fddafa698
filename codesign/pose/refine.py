"""Pose refinement: a zero-initialised se(3) correction per camera (BARF) or per object pose, applied to rays.

Two modes, one parameter ``delta`` (n, 6) of twists ``xi = [rho, w]`` (translation first, see
:mod:`codesign.geometry.lie`), all exactly zero at construction:

* ``mode="camera"`` — training views with noisy camera-to-world poses ``c2w`` (given as ``poses``). The
  correction is **right-multiplied**, i.e. expressed in the camera's own axes (as BARF composes its
  refinement on the camera side)::

      c2w' = c2w @ exp(xi)        ray origin o' = o + R dt,   direction d' = R dR R^T d

  where ``R`` is the rotation of ``c2w`` and ``exp(xi) = [[dR, dt], [0, 1]]``. ``rho`` is a shift of the
  camera centre in its own x (right) / y (up) / z (back) axes, ``w`` a rotation about the camera centre.
  With a world ``pivot`` (e.g. the object's centre, which object-centric cameras look at) the rotation is
  about the pivot instead, still in camera axes: ``c2w' = c2w @ P_c exp(xi) P_c^-1`` with ``P_c`` the
  translation to the pivot in camera ``c``'s axes (taken from the stored poses). For cameras that look at an
  object from ~its size away this decouples "turn the camera" from "move it sideways" — without the pivot
  both shift the image alike and the photometric loss has a long, flat valley between them.
* ``mode="object"`` — scene frames whose object-to-camera poses ``obj2cam`` are noisy; rays live in the
  object frame (they were made from ``cam2obj = obj2cam^-1``). The correction is right-multiplied on
  ``obj2cam`` about a pivot ``p`` (default the object origin; pass the AABB centre), in object axes::

      obj2cam' = obj2cam @ P exp(xi) P^-1,  P = translation(p)
      o' = p + dR^T (o - p - dt),   d' = dR^T d

  so ``w`` turns the object about its centre and ``rho`` shifts it, neither moving the camera.

Either way ``forward(view_idx, origins, dirs)`` is the ``ray_transform`` contract of
:func:`codesign.optim.train.train_field`: it is written as ``o + (change)`` with the change computed from
``exp(xi) - I``, so at step 0 (``delta == 0``) the rays come back **bit for bit** unchanged, while the
gradient w.r.t. ``delta`` is finite (the Lie maps use their Taylor series at 0).

Example:
    >>> c2w = torch.eye(4).expand(3, 4, 4)
    >>> ref = PoseRefiner(3, mode="camera", poses=c2w)
    >>> o, d = torch.zeros(5, 3), torch.nn.functional.normalize(torch.randn(5, 3), dim=-1)
    >>> o2, d2 = ref(torch.tensor([0, 1, 2, 0, 1]), o, d)
    >>> o2.equal(o) and d2.equal(d)
    True
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Literal, assert_never

import torch
from torch import Tensor, nn

from codesign.data.types import Frame
from codesign.geometry.align import pose_errors
from codesign.geometry.camera import invert_pose, pixel_rays
from codesign.geometry.lie import se3_exp
from codesign.render.renderer import FieldFn, RenderSettings, render_rays
from codesign.progress import bar

__all__ = [
    "PoseMode",
    "PoseRefiner",
    "PhotometricResult",
    "PhotometricSchedule",
    "optimize_poses_photometric",
    "mask_box",
    "refine_object_pose",
    "refine_frame_poses",
    "frozen_parameters",
    "OBJECT_POSE_SCHEDULE",
]

PoseMode = Literal["camera", "object"]


def _check_poses(poses: Tensor, n: int, who: str) -> None:
    if not isinstance(poses, Tensor) or poses.shape != (n, 4, 4):
        shape = tuple(poses.shape) if isinstance(poses, Tensor) else type(poses).__name__
        raise ValueError(f"{who}: poses must be a ({n}, 4, 4) tensor, got {shape}")


class PoseRefiner(nn.Module):
    """Learnable se(3) correction per camera (``mode="camera"``) or per object pose (``mode="object"``).

    Args:
        n_cameras: number of poses refined (views of the dataset, or frames).
        mode: see the module docstring.
        poses: (n, 4, 4) the poses the rays are made from; required in ``"camera"`` mode (their rotations
            carry the correction from camera to world axes), stored as a buffer; optional in ``"object"``
            mode (then :meth:`corrected_poses` needs them passed).
        pivot: (3,) point the correction rotates about: world point in ``"camera"`` mode (default the camera
            centre, as BARF), object-frame point in ``"object"`` mode (default the object origin).
        translation_scale: metres per unit of ``delta``'s translation part (``rho = translation_scale *
            delta[:, :3]``). Adam moves every component by about its learning rate per step, so with the
            camera distance here one rate suits both parts: a rotation step ``lr`` (radians) about a pivot
            at that distance moves the camera as far as a translation step. BARF's rates are for scenes
            ~4 units across; in metres on a 0.1 m object, ``translation_scale=1`` makes translation steps
            ~10x too large.

    Attributes:
        delta: ``nn.Parameter`` (n, 6), zeros: twists ``[rho, w]``.
        frozen: when ``True`` the correction is applied but gets no gradient (default ``False``).
    """

    def __init__(
        self,
        n_cameras: int,
        *,
        mode: PoseMode = "camera",
        poses: Tensor | None = None,
        pivot: Tensor | None = None,
        translation_scale: float = 1.0,
    ) -> None:
        super().__init__()
        if not translation_scale > 0:
            raise ValueError(f"PoseRefiner: translation_scale must be > 0, got {translation_scale}")
        self.translation_scale = float(translation_scale)
        if int(n_cameras) < 1:
            raise ValueError(f"PoseRefiner: n_cameras must be >= 1, got {n_cameras}")
        self.n_cameras = int(n_cameras)
        match mode:
            case "camera":
                if poses is None:
                    raise ValueError("PoseRefiner(mode='camera') needs poses=(n, 4, 4) camera-to-world matrices")
            case "object":
                pass
            case _:
                assert_never(mode)
        self.mode: PoseMode = mode
        if poses is not None:
            _check_poses(poses, self.n_cameras, "PoseRefiner")
            self.register_buffer("poses", poses.detach().clone())
        else:
            self.poses = None
        self.has_pivot = pivot is not None
        p = torch.zeros(3) if pivot is None else torch.as_tensor(pivot, dtype=torch.float32).detach().clone()
        if p.shape != (3,):
            raise ValueError(f"PoseRefiner: pivot must be (3,), got {tuple(p.shape)}")
        self.register_buffer("pivot", p)
        self.delta = nn.Parameter(torch.zeros(self.n_cameras, 6))
        self.frozen = False

    def param_group(self, lr: float, **extra) -> dict:
        """A torch optimiser parameter group for ``delta`` (named ``"pose"``), e.g. for ``train_field``'s
        ``extra_param_groups``.

        A torch optimiser built directly on this dict keeps the very object, so a
        :class:`codesign.pose.schedule.PoseLRSchedule` built on it drives the optimiser's learning rate.
        ``train_field`` copies its groups and decays every group's rate by its own ``lr_decay`` instead.
        """
        return {"params": [self.delta], "lr": float(lr), "name": "pose", **extra}

    def _pivot_in_cameras(self) -> Tensor:
        """(n, 3) the world pivot in each stored camera's axes, ``R^T (p - c)``."""
        R, c = self.poses[:, :3, :3], self.poses[:, :3, 3]
        return ((self.pivot.to(R.dtype) - c)[:, None, :] @ R)[:, 0, :]

    def _local(self) -> Tensor:
        """(n, 4, 4) the correction as it multiplies the stored pose on the right: ``P exp(xi) P^-1``."""
        E = self.transforms()
        if not self.has_pivot:
            return E
        p = self._pivot_in_cameras().to(E.dtype) if self.mode == "camera" else self.pivot.to(E.dtype).expand(self.n_cameras, 3)
        out = E.clone()
        out[:, :3, 3] = E[:, :3, 3] + p - (E[:, :3, :3] @ p[..., None])[..., 0]
        return out

    def transforms(self) -> Tensor:
        """(n, 4, 4) ``exp(xi)``, ``xi = [translation_scale * delta[:, :3], delta[:, 3:]]``, in the parameter's dtype.

        While :attr:`frozen` is set, ``delta`` enters detached: the rays carry the current correction but no
        gradient reaches it, so an optimiser skips it (warm-up, see :class:`codesign.pose.schedule.PoseWarmup`).
        """
        delta = self.delta.detach() if self.frozen else self.delta
        if self.translation_scale == 1.0:
            return se3_exp(delta)
        xi = torch.cat([delta[:, :3] * self.translation_scale, delta[:, 3:]], dim=-1)
        return se3_exp(xi)

    def forward(self, view_idx: Tensor, origins: Tensor, dirs: Tensor) -> tuple[Tensor, Tensor]:
        """Corrected rays.

        Args:
            view_idx: (R,) integer index of each ray's camera / frame.
            origins, dirs: (R, 3) rays made from the uncorrected poses (world frame for cameras, object
                frame for object poses).

        Returns:
            origins, dirs (R, 3) in the dtype of ``origins``; differentiable w.r.t. ``delta``; exactly the
            inputs while ``delta`` is zero.
        """
        if origins.ndim != 2 or origins.shape[-1] != 3 or dirs.shape != origins.shape:
            raise ValueError(
                f"PoseRefiner: origins and dirs must both be (R, 3), got {tuple(origins.shape)} and {tuple(dirs.shape)}"
            )
        view_idx = torch.as_tensor(view_idx, device=origins.device).long().reshape(-1)
        if view_idx.shape[0] != origins.shape[0]:
            raise ValueError(f"PoseRefiner: view_idx has {view_idx.shape[0]} entries for {origins.shape[0]} rays")
        if view_idx.numel() and (int(view_idx.min()) < 0 or int(view_idx.max()) >= self.n_cameras):
            raise ValueError(f"PoseRefiner: view_idx must lie in [0, {self.n_cameras}), got {view_idx.min()}..{view_idx.max()}")
        E = self.transforms().to(origins.dtype)
        eye = torch.eye(3, dtype=origins.dtype, device=origins.device)
        dR_minus_I = (E[:, :3, :3] - eye)[view_idx]  # (R, 3, 3), exactly 0 at delta = 0
        dR = E[:, :3, :3][view_idx]
        dt = E[:, :3, 3][view_idx]
        mode: PoseMode = self.mode
        match mode:
            case "camera":
                Rc = self.poses[:, :3, :3].to(origins.dtype)[view_idx]  # (R, 3, 3)
                d_cam = (Rc.transpose(-1, -2) @ dirs[..., None])  # R^T d
                new_d = dirs + (Rc @ (dR_minus_I @ d_cam))[..., 0]
                if self.has_pivot:
                    # T = P exp(xi) P^-1 with the pivot in camera axes: translation (I - dR) p_c + dt.
                    p_c = self._pivot_in_cameras().to(origins.dtype)[view_idx]
                    shift = dt - (dR_minus_I @ p_c[..., None])[..., 0]
                else:
                    shift = dt
                new_o = origins + (Rc @ shift[..., None])[..., 0]
            case "object":
                p = self.pivot.to(origins.dtype)
                rel = origins - p
                dRt_minus_I = dR_minus_I.transpose(-1, -2)
                new_o = origins + (dRt_minus_I @ rel[..., None])[..., 0] - (dR.transpose(-1, -2) @ dt[..., None])[..., 0]
                new_d = dirs + (dRt_minus_I @ dirs[..., None])[..., 0]
            case _:
                assert_never(mode)
        return new_o, new_d

    def corrected_poses(self, poses: Tensor | None = None) -> Tensor:
        """Corrected poses (n, 4, 4) in the mode's convention.

        ``poses @ P exp(delta) P^-1`` (``P`` = identity without a pivot): ``c2w`` in camera mode,
        ``obj2cam`` in object mode. ``poses`` defaults to the stored ones.
        """
        poses = self.poses if poses is None else poses
        if poses is None:
            raise ValueError("PoseRefiner.corrected_poses: pass the (n, 4, 4) object-to-camera poses")
        _check_poses(poses, self.n_cameras, "PoseRefiner.corrected_poses")
        # With a pivot in camera mode, P_c comes from the stored poses (those the rays were made from).
        return poses @ self._local().to(poses.dtype)


@dataclass
class PhotometricResult:
    """Outcome of :func:`optimize_poses_photometric`.

    Attributes:
        poses: (n, 4, 4) refined poses (mode's convention: c2w for cameras, obj2cam for objects).
        losses: mean squared error per step.
        refiner: the trained :class:`PoseRefiner`.
    """

    poses: Tensor
    losses: list[float]
    refiner: PoseRefiner


@contextmanager
def frozen_parameters(module):
    """Turn off ``requires_grad`` of a module's parameters for the duration (restored afterwards), so a
    frozen field's weights get no gradient computed while only the poses are optimised."""
    params = [p for p in module.parameters() if p.requires_grad] if isinstance(module, nn.Module) else []
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


def _pixel_sets(masks: list[Tensor] | None, shapes: list[tuple[int, int]], device) -> list[Tensor]:
    """Integer pixel (u, v) lists to sample from, per view: the whole image or the pixels of a mask."""
    out = []
    for i, (h, w) in enumerate(shapes):
        if masks is None or masks[i] is None:
            vv, uu = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
            pix = torch.stack([uu.reshape(-1), vv.reshape(-1)], -1)
        else:
            m = masks[i]
            if m.shape != (h, w):
                raise ValueError(f"optimize_poses_photometric: mask {i} has shape {tuple(m.shape)}, image is {(h, w)}")
            vv, uu = torch.nonzero(m > 0.5, as_tuple=True)
            pix = torch.stack([uu, vv], -1)
            if pix.shape[0] == 0:
                raise ValueError(f"optimize_poses_photometric: mask {i} selects no pixel")
        out.append(pix.to(device))
    return out


@dataclass(frozen=True)
class PhotometricSchedule:
    """How :func:`optimize_poses_photometric` steps the poses: Adam on the refiner's ``delta``."""

    steps: int = 200
    """Adam steps."""
    lr: float = 1e-3
    """Learning rate at the first step."""
    lr_end: float | None = None
    """Learning rate reached at the last step by exponential decay (``None``: constant)."""
    n_rays: int = 1024
    """Rays per step, spread evenly over all poses."""
    seed: int = 0
    """Seeds the ray sampler."""


def optimize_poses_photometric(
    field_fn: FieldFn,
    refiner: PoseRefiner,
    intrinsics: list,
    images: Tensor | list[Tensor],
    *,
    masks: list[Tensor] | None = None,
    backgrounds: list[Tensor] | Tensor | None = None,
    schedule: PhotometricSchedule = PhotometricSchedule(),
    render_kw: dict | None = None,
) -> PhotometricResult:
    """Refine poses against images of a **frozen** field by photometric least squares (Adam on ``delta``).

    This is the test-time pose optimisation of BARF / UP-NeRF evaluation (``refiner.mode == "camera"``: its
    poses are c2w initialised through the train-set alignment) and object-pose refinement in frames
    (``"object"``: its poses are obj2cam, rays are made in the object frame from their inverse).

    Args:
        field_fn: the frozen field callable; its parameters get no gradient here (only ``delta`` is stepped).
        refiner: a :class:`PoseRefiner` holding the (n, 4, 4) initial poses, its mode, pivot (e.g. the object's
            AABB centre) and translation scale (e.g. the camera-to-object distance); it is moved to the poses'
            device and its ``delta`` is what is optimised (from its current value).
        intrinsics: one :class:`~codesign.geometry.camera.Intrinsics` per pose.
        images: (n, H, W, 3) or a list of (H_i, W_i, 3) target images, sRGB in [0, 1].
        masks: optional per-view (H, W) pixel selections (rays are drawn only where > 0.5).
        backgrounds: colour (3,) behind the field, or per-view (H, W, 3) background images.
        schedule: steps, learning rates, rays per step and seed (:class:`PhotometricSchedule`).
        render_kw: keyword arguments of :func:`codesign.render.renderer.render_rays` (``near``, ``far``,
            ``aabb``, ``n_samples``, ...).
    """
    poses = refiner.poses
    if poses is None:
        raise ValueError("optimize_poses_photometric: the refiner must hold the (n, 4, 4) poses (PoseRefiner(poses=...))")
    n = poses.shape[0]
    if len(intrinsics) != n or len(images) != n:
        raise ValueError(
            f"optimize_poses_photometric: got {n} poses, {len(intrinsics)} intrinsics and {len(images)} images"
        )
    steps, lr, lr_end = schedule.steps, schedule.lr, schedule.lr_end
    if steps < 0 or schedule.n_rays < 1:
        raise ValueError(
            f"optimize_poses_photometric: steps must be >= 0 and n_rays >= 1, got {steps}, {schedule.n_rays}"
        )
    render_kw = dict(render_kw or {})
    render_kw.setdefault("near", 0.0)
    render_kw.setdefault("far", 1e3)
    device = poses.device
    refiner.to(device)
    c2w = poses if refiner.mode == "camera" else invert_pose(poses)
    shapes = [(int(img.shape[0]), int(img.shape[1])) for img in images]
    sampler = _PixelSampler(intrinsics, c2w, images, _pixel_sets(masks, shapes, device), backgrounds,
                            per_view=max(1, schedule.n_rays // n), seed=schedule.seed)
    opt = torch.optim.Adam([refiner.delta], lr=lr)
    gamma = 1.0 if lr_end is None or steps == 0 else (lr_end / lr) ** (1.0 / max(steps, 1))
    with frozen_parameters(field_fn):
        losses = _photometric_steps(field_fn, refiner, opt, sampler, steps=steps, gamma=gamma, render_kw=render_kw)
    with torch.no_grad():
        refined = refiner.corrected_poses(poses)
    return PhotometricResult(poses=refined.detach(), losses=losses, refiner=refiner)


class _PixelSampler:
    """Draws ``per_view`` pixels of every view per step (seeded once): their rays at the initial poses ``c2w``,
    each ray's view, its target colour and, with ``backgrounds``, the colour behind it."""

    def __init__(self, intrinsics: list, c2w: Tensor, images, pix_sets: list[Tensor], backgrounds, *, per_view: int,
                 seed: int) -> None:
        self.intrinsics, self.c2w, self.images, self.pix_sets = intrinsics, c2w, images, pix_sets
        self.backgrounds, self.per_view = backgrounds, per_view
        self.gen = torch.Generator(device="cpu").manual_seed(int(seed))

    def draw(self) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None]:
        """View index (R,), origins and directions (R, 3), targets (R, 3) and backgrounds (R, 3) or ``None``."""
        c2w, backgrounds, per_view = self.c2w, self.backgrounds, self.per_view
        device, dtype = c2w.device, c2w.dtype
        os_, ds_, ids_, tgt_, bgs_ = [], [], [], [], []
        for i in range(c2w.shape[0]):
            pix = self.pix_sets[i]
            pick = pix[torch.randint(0, pix.shape[0], (per_view,), generator=self.gen).to(device)]
            o, d = pixel_rays(self.intrinsics[i], c2w[i], pixels=pick.to(dtype) + 0.5)
            os_.append(o)
            ds_.append(d)
            ids_.append(torch.full((per_view,), i, dtype=torch.long, device=device))
            tgt_.append(self.images[i].to(device=device, dtype=dtype)[pick[:, 1], pick[:, 0]])
            if backgrounds is not None:
                bg = backgrounds[i] if isinstance(backgrounds, (list, tuple)) or backgrounds.ndim == 4 else backgrounds
                bg = torch.as_tensor(bg, dtype=dtype, device=device)
                bgs_.append(bg.expand(per_view, 3) if bg.shape == (3,) else bg[pick[:, 1], pick[:, 0]])
        return torch.cat(ids_), torch.cat(os_), torch.cat(ds_), torch.cat(tgt_), torch.cat(bgs_) if bgs_ else None


def _photometric_steps(field_fn, refiner: PoseRefiner, opt, sampler: _PixelSampler, *, steps: int, gamma: float,
                       render_kw: dict) -> list[float]:
    losses: list[float] = []
    for _ in range(steps):
        ids, o, d, tgt, bg = sampler.draw()
        o, d = refiner(ids, o, d)
        out = render_rays(o, d, field_fn, RenderSettings(background=bg, **render_kw))
        loss = ((out["rgb"] - tgt) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        for g in opt.param_groups:
            g["lr"] *= gamma
        losses.append(float(loss.detach()))
    return losses


def mask_box(mask: Tensor, dilate: int = 4) -> tuple[int, int, int, int]:
    """Pixel box ``(u0, v0, u1, v1)`` (half-open) around a mask's pixels, grown by ``dilate`` pixels per side."""
    if mask.ndim != 2:
        raise ValueError(f"mask_box: mask must be (H, W), got {tuple(mask.shape)}")
    vv, uu = torch.nonzero(mask > 0.5, as_tuple=True)
    if vv.numel() == 0:
        raise ValueError("mask_box: the mask is empty (no pixel > 0.5): the object is not in view")
    h, w = mask.shape
    return (
        max(int(uu.min()) - dilate, 0),
        max(int(vv.min()) - dilate, 0),
        min(int(uu.max()) + 1 + dilate, w),
        min(int(vv.max()) + 1 + dilate, h),
    )


_OBJECT_BOX_DILATE = 6
"""Pixels :func:`refine_object_pose` grows a frame's mask box by: where the object can be, given a small pose error."""

OBJECT_POSE_SCHEDULE = PhotometricSchedule(steps=150, lr=5e-3, lr_end=5e-4)
""":func:`refine_object_pose`'s default schedule (``dataclasses.replace`` it to change a field)."""


def refine_object_pose(
    field_fn: FieldFn,
    frame: Frame,
    *,
    schedule: PhotometricSchedule = OBJECT_POSE_SCHEDULE,
    aabb: Tensor | None = None,
    n_samples: int = 48,
) -> Tensor:
    """Refine a frame's object-to-camera pose by photometric alignment of the base field's render to its image.

    The field is rendered over the frame's background photo, only for rays inside the box of the frame's
    mask grown by 6 pixels (where the object can be, given a small pose error); the loss is the
    squared error to ``frame.image`` there. The object rotates about the centre of ``aabb``, and translation
    steps are scaled by the camera's distance to it (see :class:`PoseRefiner`).

    Args:
        field_fn: the frozen base field (object frame).
        frame: a :class:`~codesign.data.types.Frame` with ``image`` (the photo with the object).
        schedule: Adam's steps, learning rates, rays per step and seed (:class:`PhotometricSchedule`).
        aabb: (2, 3) object box; defaults to ``field_fn.aabb``.
        n_samples: samples per ray.

    Returns:
        (4, 4) refined ``obj2cam`` (detached), same dtype as ``frame.obj2cam``.
    """
    if frame.image is None:
        raise ValueError(f"refine_object_pose: frame {frame.name!r} has no image (the photo with the object) to align to")
    if aabb is None:
        aabb = getattr(field_fn, "aabb", None)
        if aabb is None:
            raise ValueError("refine_object_pose: pass aabb=(2, 3) (the field has no .aabb attribute)")
    aabb = torch.as_tensor(aabb).to(dtype=frame.obj2cam.dtype, device=frame.obj2cam.device)
    H, W = frame.K.height, frame.K.width
    if frame.image.shape != (H, W, 3) or frame.background.shape != (H, W, 3) or frame.mask.shape != (H, W):
        raise ValueError(
            f"refine_object_pose: frame {frame.name!r} image/background/mask must be {(H, W, 3)}/{(H, W, 3)}/{(H, W)}"
        )
    u0, v0, u1, v1 = mask_box(frame.mask, _OBJECT_BOX_DILATE)
    box = torch.zeros(H, W, dtype=frame.obj2cam.dtype)
    box[v0:v1, u0:u1] = 1.0
    # Bounds from the camera's distance to the box: samples then only fall inside it (render_rays clips).
    centre = 0.5 * (aabb[0] + aabb[1])
    radius = 0.5 * float(torch.linalg.norm(aabb[1] - aabb[0]))
    dist = float(torch.linalg.norm(frame.cam2obj[:3, 3] - centre))
    near, far = max(dist - radius, 1e-4), dist + radius
    refiner = PoseRefiner(1, mode="object", poses=frame.obj2cam[None], pivot=centre, translation_scale=dist)
    res = optimize_poses_photometric(
        field_fn,
        refiner,
        [frame.K],
        [frame.image],
        masks=[box],
        backgrounds=[frame.background],
        schedule=schedule,
        render_kw=dict(near=near, far=far, aabb=aabb, n_samples=n_samples),
    )
    if not math.isfinite(res.losses[-1] if res.losses else 0.0):
        raise ValueError(f"refine_object_pose: the photometric loss became non-finite on frame {frame.name!r}")
    return res.poses[0]


def refine_frame_poses(
    field_fn: FieldFn,
    frames: list[Frame],
    *,
    aabb: Tensor | None = None,
    schedule: PhotometricSchedule = OBJECT_POSE_SCHEDULE,
    n_samples: int = 48,
    progress: bool = False,
) -> tuple[list[Frame], dict[str, float]]:
    """Refine the object pose of every frame (:func:`refine_object_pose`), e.g. before co-design.

    Args:
        frames: frames with ``image`` (the photo with the object) whose ``obj2cam`` may be noisy.
        aabb, schedule, n_samples: passed to :func:`refine_object_pose`.
        progress: a progress bar over the frames on stderr (each takes about a minute on a 2-core CPU).

    Returns:
        New frames (same background, intrinsics, mask, image, name) with the refined ``obj2cam``, and a
        summary: ``frames``, ``mean_change_deg`` / ``max_change_deg`` (rotation applied) and
        ``mean_change_m`` (translation applied).
    """
    missing = [f.name or str(i) for i, f in enumerate(frames) if f.image is None]
    if missing:
        raise ValueError(
            f"refine_frame_poses: frame(s) {', '.join(missing[:3])} have no image (photo with the object) to align "
            "the object pose to; give frames with images or turn object-pose refinement off"
        )
    out, rot, trans = [], [], []
    for f in bar(frames, desc="refine object poses", unit="frame", enabled=progress):
        T = refine_object_pose(field_fn, f, schedule=schedule, aabb=aabb, n_samples=n_samples).to(f.obj2cam.dtype)
        r, t = pose_errors(T[None].double(), f.obj2cam[None].double())
        rot.append(float(r))
        trans.append(float(t))
        out.append(replace(f, obj2cam=T))
    n = max(len(frames), 1)
    summary = {
        "frames": float(len(frames)),
        "mean_change_deg": sum(rot) / n,
        "max_change_deg": max(rot, default=0.0),
        "mean_change_m": sum(trans) / n,
    }
    return out, summary
