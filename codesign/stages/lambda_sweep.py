"""The λ-sweep stage (``codesign optimize --sweep``): one co-design run per λ of ``optimize.lambdas``, each
scored on the held-out frames: held-out success and IoU against the mean ΔE2000 (the Pareto front).

Not the sweep command (:mod:`codesign.sweep`: many runs as Ray tasks); this is one stage of one run.

Inputs: the base field, the optimisation and held-out frames, the estimator, the base render in the held-out
frames. Outputs: ``sweep.json`` (one row per λ); metric ``sweep`` (the same rows). While it runs, the rows
finished so far are in ``checkpoints/lambda_sweep.json`` and the λ under way checkpoints its co-design to
``checkpoints/lambda_sweep_N.pt`` (removed once its row is kept), so a killed run keeps the finished λ values
and continues the current one from its checkpoint.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from typing import Any

from torch import Tensor

from codesign.base_field import BaseModel
from codesign.data.types import Frame
from codesign.progress import say
from codesign.runfolder import RunFolder, write_json
from codesign.scene import Scene
from codesign.scoring import change_size, frames_tensors, heldout_scores
from codesign.stages import Stage
from codesign.stages.codesign import optimise_perturbation

__all__ = ["LambdaSweepStage", "DEFAULT_LAMBDAS"]

DEFAULT_LAMBDAS = (0.0, 0.03, 0.1, 0.3, 1.0, 3.0)
_ROWS = "checkpoints/lambda_sweep.json"


@dataclass
class LambdaSweepStage(Stage):
    """The λ sweep; the result is its rows (``lam``, ``iou_after``, ``success_rate_after``, ``delta_e_mean``, ...)."""

    name = "lambda_sweep"
    outputs = ("sweep.json",)

    scene: Scene
    base: BaseModel
    aabb: Tensor
    train_frames: list[Frame]
    heldout: list[Frame]
    estimator: Any
    before_img: Tensor | None  # the base render in the held-out frames; None when done
    quiet: bool = False

    def compute(self, run: RunFolder) -> tuple[list[dict], dict[str, Any]]:
        from codesign.fields.perturbation import PerturbedField

        scene, base, aabb, heldout = self.scene, self.base, self.aabb, self.heldout
        lams = scene.cfg.optimize.lambdas or DEFAULT_LAMBDAS
        # λ is the only budget in the sweep (the ΔE hinge is off), so the front shows λ's own trade-off.
        sweep_scene = replace(scene, cfg=replace(scene.cfg, optimize=replace(scene.cfg.optimize, delta_e_weight=0.0)))
        _, masks = frames_tensors(heldout)
        rows_file = run.file(_ROWS)
        rows = json.loads(rows_file.read_text()) if run.resumed and rows_file.is_file() else []
        if [r["lam"] for r in rows] != list(lams[: len(rows)]):
            rows = []  # rows of other λ values (the config changed): start over
        for i, lam in enumerate(lams):
            if i < len(rows):
                say(self.quiet, f"sweep: λ = {lam:g} done earlier")
                continue
            say(self.quiet, f"sweep: λ = {lam:g}")
            lam_cfg = replace(sweep_scene.cfg, optimize=replace(sweep_scene.cfg.optimize, lam=lam))
            lam_scene = replace(sweep_scene, cfg=lam_cfg)
            pert, m, _ = optimise_perturbation(lam_scene, base, aabb, self.train_frames, self.estimator,
                                               checkpoint=run.file(f"checkpoints/lambda_sweep_{i}.pt"),
                                               quiet=self.quiet, heldout=heldout)
            img, sc = heldout_scores(scene, base, aabb, heldout, self.estimator, PerturbedField(base.field, pert))
            ch = change_size(self.before_img, img, masks)
            rows.append({"lam": lam, "iou_after": float(sc["iou"].mean()),
                         "mean_prob_after": float(sc["mean_prob"].mean()),
                         "success_rate_after": float(sc["success"].mean()),
                         "delta_e_mean": ch["change.delta_e2000.mean"], "delta_e_p95": ch["change.delta_e2000.p95"],
                         "optimize_s": m["timing.optimize_s"]})
            write_json(rows_file, rows)
            # Its row is kept: the λ's checkpoint (as large as the perturbation and Adam's state) is not needed.
            (run.path / "checkpoints" / f"lambda_sweep_{i}.pt").unlink(missing_ok=True)
        write_json(run.file(self.outputs[0]), rows)
        return rows, {"sweep": rows}

    def load(self, run: RunFolder) -> list[dict]:
        return json.loads((run.path / self.outputs[0]).read_text())
