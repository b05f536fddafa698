"""L1 data: shared types and dataset loaders (heavy optional modules such as synth are imported on use)."""

from codesign.data.blender import load_transforms, write_transforms
from codesign.data.llff import load_llff, write_poses_bounds
from codesign.data.types import Frame, FrameSet, ViewDataset

__all__ = [
    "ViewDataset",
    "Frame",
    "FrameSet",
    "load_transforms",
    "write_transforms",
    "load_llff",
    "write_poses_bounds",
]
