"""The object-pose stage (``optimize.refine_object_pose``): align each frame's object pose to its photo.

Inputs: the base field, the scene frames. Outputs: ``checkpoints/object_poses.pt`` (the refined ``obj2cam``
of every optimisation and held-out frame); metrics ``pose.train.*``, ``pose.heldout.*``
(:func:`codesign.pose.refine_frame_poses`). A resumed run puts the saved poses into the frames.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import torch
from torch import Tensor

from codesign.base_field import BaseModel
from codesign.data.types import FrameSet
from codesign.errors import InputError
from codesign.io import load_checkpoint, save_checkpoint
from codesign.progress import say
from codesign.runfolder import RunFolder
from codesign.stages import Stage

__all__ = ["PosesStage"]


@dataclass
class PosesStage(Stage):
    """Refine the frames' object poses; the result is the :class:`FrameSet` with the refined poses."""

    name = "poses"
    outputs = ("checkpoints/object_poses.pt",)

    base: BaseModel
    aabb: Tensor
    frames: FrameSet
    steps: int
    seed: int
    quiet: bool = False

    def compute(self, run: RunFolder) -> tuple[FrameSet, dict[str, Any]]:
        from codesign.pose import OBJECT_POSE_SCHEDULE, refine_frame_poses

        fs = self.frames
        say(self.quiet, f"refining the object pose of {len(fs.train) + len(fs.heldout)} frames")
        kw = dict(aabb=self.aabb, schedule=replace(OBJECT_POSE_SCHEDULE, steps=self.steps, seed=self.seed),
                  progress=not self.quiet)
        train, pose_train = refine_frame_poses(self.base.field, fs.train, **kw)
        heldout, pose_heldout = refine_frame_poses(self.base.field, fs.heldout, **kw)
        save_checkpoint(run.file(self.outputs[0]), {"train": [f.obj2cam for f in train],
                                                    "heldout": [f.obj2cam for f in heldout]})
        metrics = {**{f"pose.train.{k}": v for k, v in pose_train.items()},
                   **{f"pose.heldout.{k}": v for k, v in pose_heldout.items()}}
        return replace(fs, train=train, heldout=heldout), metrics

    def load(self, run: RunFolder) -> FrameSet:
        st = load_checkpoint(run.path / self.outputs[0])
        fs = self.frames
        if len(st["train"]) != len(fs.train) or len(st["heldout"]) != len(fs.heldout):
            raise InputError(f"{run.path / self.outputs[0]} holds the poses of other frames than this run's; "
                             "resume with the scene it was started with")
        put = lambda frames, poses: [replace(f, obj2cam=torch.as_tensor(T)) for f, T in zip(frames, poses)]  # noqa: E731
        return replace(fs, train=put(fs.train, st["train"]), heldout=put(fs.heldout, st["heldout"]))
