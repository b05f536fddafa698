"""The data types every stage shares: posed views of an object, and scene frames to composite it into.

Images are float32 (H, W, 3) sRGB in [0, 1] (batched: (N, H, W, 3)); masks are float32 (H, W) in [0, 1];
depth is metric z-depth (distance along the camera's viewing axis, as pyrender returns it), 0 where empty.
Poses follow :mod:`codesign.geometry.camera`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from codesign.geometry.camera import Intrinsics, invert_pose

__all__ = ["ViewDataset", "Frame", "FrameSet", "check_no_heldout"]


@dataclass
class ViewDataset:
    """Posed images of one object (or scene): the base NeRF's training data.

    Attributes:
        images: (N, H, W, 3) float32 sRGB in [0, 1].
        intrinsics: one :class:`Intrinsics` per view.
        c2w: (N, 4, 4) float32 camera-to-world poses, OpenGL axes.
        masks: optional (N, H, W) object masks; when given, training is object-only.
        depths: optional (N, H, W) metric z-depth, 0 where there is no object.
        names: one name (relative file path) per view.
        aabb: optional (2, 3) axis-aligned box [min, max] that contains the object.
        background: colour (3,) that the images show where the mask is 0 (synthesised data).
        ndc: forward-facing (LLFF) scene whose rays should be mapped to NDC.
        near_far: optional (N, 2) per-view near/far depth bounds (LLFF).
        aabb_source: where ``aabb`` came from, e.g. ``"from transforms.json 'aabb'"`` (:mod:`codesign.data.bounds`).
        sfm_depth: optional (K, 4) float32 rows ``[view, u, v, t]``: pixel ``(u, v)`` of view ``view`` saw a
            structure-from-motion point at distance ``t`` along its ray (a capture's COLMAP model,
            :func:`codesign.data.colmap_model.keypoint_depths`).
    """

    images: Tensor
    intrinsics: list[Intrinsics]
    c2w: Tensor
    masks: Tensor | None = None
    depths: Tensor | None = None
    names: list[str] = field(default_factory=list)
    aabb: Tensor | None = None
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ndc: bool = False
    near_far: Tensor | None = None  # optional (N, 2) per-view bounds (LLFF)
    aabb_source: str = ""
    sfm_depth: Tensor | None = None

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def subset(self, idx: list[int] | Tensor) -> "ViewDataset":
        idx = torch.as_tensor(idx, dtype=torch.long)
        pick = lambda t: None if t is None else t[idx]  # noqa: E731
        return ViewDataset(
            images=self.images[idx],
            intrinsics=[self.intrinsics[i] for i in idx.tolist()],
            c2w=self.c2w[idx],
            masks=pick(self.masks),
            depths=pick(self.depths),
            names=[self.names[i] for i in idx.tolist()] if self.names else [],
            aabb=self.aabb,
            background=self.background,
            ndc=self.ndc,
            near_far=pick(self.near_far),
            aabb_source=self.aabb_source,
            sfm_depth=self._sfm_depth_of(idx),
        )

    def _sfm_depth_of(self, idx: Tensor) -> Tensor | None:
        """The rows of :attr:`sfm_depth` of the views ``idx``, renumbered to their place in ``idx`` (a view
        picked twice keeps its rows once, at its last place)."""
        if self.sfm_depth is None:
            return None
        new = torch.full((len(self),), -1, dtype=torch.long)
        new[idx] = torch.arange(len(idx))
        rows = self.sfm_depth[new[self.sfm_depth[:, 0].long()] >= 0]  # a copy (boolean indexing)
        rows[:, 0] = new[rows[:, 0].long()].to(rows.dtype)
        return rows


@dataclass
class Frame:
    """One scene frame: a background photo, its camera, and where the object sits in it.

    Attributes:
        background: (H, W, 3) the real photo without the object.
        K: the photo's intrinsics.
        obj2cam: (4, 4) object-to-camera pose, OpenGL camera axes.
        mask: (H, W) ground-truth object mask at that pose.
        image: optional (H, W, 3) photo *with* the object (the reference for pose refinement / GT composite).
        name: identifier (background name and view index).
        target: optional (H, W) region the estimator should find when it is not the whole object: a region of
            the object's texture (a logo, the label's text) projected into the frame
            (:class:`codesign.data.frames.TextureRegion`); None: the object's silhouette ``mask``.
    """

    background: Tensor
    K: Intrinsics
    obj2cam: Tensor
    mask: Tensor
    image: Tensor | None = None
    name: str = ""
    target: Tensor | None = None

    @property
    def task_target(self) -> Tensor:
        """(H, W) what the estimator should find: ``target`` when set, else the object's silhouette."""
        return self.mask if self.target is None else self.target

    @property
    def cam2obj(self) -> Tensor:
        """Camera-to-object pose: the camera's c2w when the object frame is the world frame."""
        return invert_pose(self.obj2cam)


@dataclass
class FrameSet:
    """Frames split into those the optimiser may use and held-out ones (other views and backgrounds)."""

    train: list[Frame]
    heldout: list[Frame]


def check_no_heldout(frames: Sequence[Frame], heldout: Sequence[Frame]) -> None:
    """Raise ``ValueError`` when a held-out frame, by identity or by (non-empty) name, is among ``frames``.

    The one guard that held-out frames never reach the optimisation (the co-design objective, texture
    optimisation): the error names up to three of the leaked frames.
    """
    ids = {id(f) for f in heldout}
    names = {f.name for f in heldout if f.name}
    leaked = [f.name or f"#{i}" for i, f in enumerate(frames) if id(f) in ids or (f.name and f.name in names)]
    if leaked:
        raise ValueError(f"held-out frames must never be optimised on; found {leaked[:3]} among the optimisation frames")
