"""The base stage: train the base field on the scene's views (or a dataset) and score it on held-out views.

Inputs: the scene (its ``[views]`` and ``[train]``), or a dataset's views. Outputs: ``checkpoints/base.pt``
(:func:`codesign.base_field.save_base`), ``train_history.json``; metrics ``base.*`` (``codesign train``:
without the ``base.`` prefix), ``timing.views_s``, ``timing.train_s``. Training checkpoints to
``checkpoints/base_train.pt`` every 25 steps, so a run killed while it trains continues from there; a run
killed after the stage loads ``base.pt``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from torch import Tensor

from codesign.base_field import BaseModel, load_base, train_base
from codesign.data.types import ViewDataset
from codesign.progress import say
from codesign.runfolder import RunFolder
from codesign.scene import Scene
from codesign.stages import Stage

__all__ = ["BaseStage"]


@dataclass
class BaseStage(Stage):
    """Train (or load) the base field; the result is ``(BaseModel, aabb)``."""

    name = "base"
    outputs = ("checkpoints/base.pt",)

    scene: Scene
    views: ViewDataset | None = None  # a dataset's views (codesign train DATASET); None: the scene's own
    flat: bool = False  # codesign train's metric names: heldout.psnr, train.steps, ... (no base. prefix)
    quiet: bool = False
    video_frames: int = 0  # > 0: a path video through the training cameras, images/path.gif (codesign train)

    def compute(self, run: RunFolder) -> tuple[tuple[BaseModel, Tensor], dict[str, Any]]:
        base, metrics = train_base(self.scene, run, quiet=self.quiet, views=self.views, video_frames=self.video_frames)
        if self.flat:
            metrics = {k.removeprefix("base."): v for k, v in metrics.items()}
        else:
            say(self.quiet, f"base field: held-out object PSNR {metrics['base.heldout.psnr']:.2f} dB")
        aabb = base.field.aabb if hasattr(base.field, "aabb") else self.scene.aabb
        return (base, aabb), metrics

    def load(self, run: RunFolder) -> tuple[BaseModel, Tensor]:
        return load_base(run.path / "checkpoints" / "base.pt")
