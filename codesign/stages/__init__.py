"""The stages of ``codesign optimize``, one module each, in data-flow order, behind one protocol (:class:`Stage`).

==============  ===============================  ===========================================================
stage (mark)    module                           writes (atomically; the metrics it adds to metrics.json)
==============  ===============================  ===========================================================
``base``        :mod:`codesign.stages.base`      ``checkpoints/base.pt``, ``train_history.json``; ``base.*``
``poses``       :mod:`codesign.stages.poses`     ``checkpoints/object_poses.pt``; ``pose.*``
                                                 (only with ``optimize.refine_object_pose``)
``codesign``    :mod:`codesign.stages.codesign`  ``checkpoints/perturbation.pt``, ``history.json``, after images;
                                                 ``optimize.*``, ``heldout.after.*``, ``change.*``, ...
``bake``        :mod:`codesign.stages.bake`      ``texture/baked.obj`` (+ MTL, PNG), baked images; ``bake.*``
``crosscheck``  :mod:`codesign.stages.crosscheck`  ``images/mitsuba/``; ``crosscheck.*``
``lambda_sweep``  :mod:`codesign.stages.lambda_sweep`  ``sweep.json``; ``sweep`` (only with ``--sweep``)
``capture_poses``  :mod:`codesign.stages.capture_poses`  ``checkpoints/capture_poses.pt`` (``codesign train DATASET
                                                 --refine-poses``, before ``base``); ``pose.*``
==============  ===============================  ===========================================================

A stage is a dataclass whose fields are its inputs. :meth:`Stage.run` either loads what an earlier process
of the same run folder finished (``--resume``: the stage is :meth:`~Stage.done`) or computes it: it records
the stage as running in ``run.json``, writes its outputs atomically, merges its metrics into ``metrics.json``
and only then marks itself done. A run killed inside a stage therefore redoes only that stage, and the stages
that checkpoint as they go (base training, co-design, the λ sweep) continue from their checkpoints.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

from codesign.progress import say
from codesign.runfolder import RunFolder

__all__ = ["Stage"]


class Stage:
    """The protocol of a resumable stage: ``name`` (its done marker in run.json), ``outputs`` (the files,
    relative to the run folder, that :meth:`load` reads back), :meth:`compute` and :meth:`load`."""

    name: ClassVar[str] = ""
    outputs: ClassVar[tuple[str, ...]] = ()
    quiet: bool = False

    @classmethod
    def done(cls, run: RunFolder) -> bool:
        """Marked done in this run folder, with every output in place."""
        return run.stage_done(cls.name) and all((run.path / p).is_file() for p in cls.outputs)

    def compute(self, run: RunFolder) -> tuple[Any, dict[str, Any]]:
        """Do the work; write the outputs (atomically) into ``run``; return (result, flat metrics)."""
        raise NotImplementedError

    def load(self, run: RunFolder) -> Any:
        """The result of a done stage, read back from its outputs (its metrics are already in metrics.json)."""
        raise NotImplementedError

    def run(self, run: RunFolder, *, redo: bool = False) -> Any:
        """Load the stage's result when it is done in ``run`` (unless ``redo``), else compute it, add its metrics
        and mark it done; returns the result."""
        if not redo and self.done(run):
            say(self.quiet, f"{self.name}: done earlier in this run folder; loading its outputs")
            return self.load(run)
        run.start_stage(self.name)
        result, metrics = self.compute(run)
        run.update_metrics(metrics)
        run.mark_stage(self.name, {"finished_at": time.time()})
        return result
