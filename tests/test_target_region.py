"""Targets that are a region of the object's texture (a logo, the label's text), given as a UV-space mask image.

What a user relies on: the region is projected into each frame where it is visible (never outside the
object's silhouette), a whole-texture mask gives back the silhouette, the run scores the estimator against the
region, and a missing or empty mask image is refused before any work.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
import torch._dynamo  # noqa: E402,F401  (before pyrender's EGL context)

from codesign import cli  # noqa: E402
from codesign.data.frames import FrameCameras, TextureRegion, make_frames  # noqa: E402
from codesign.data.procedural import make_can  # noqa: E402
from tests import data_factories as F  # noqa: E402


def _mask_image(size: int = 64, left: float | None = 0.5) -> Image.Image:
    a = np.zeros((size, size), np.uint8)
    if left is None:
        a[:] = 255
    else:
        a[:, : int(size * left)] = 255
    return Image.fromarray(a)


@pytest.fixture(scope="module")
def can_frames():
    can = make_can()
    fs = make_frames(can, train_backgrounds=["skimage:coffee"], heldout_backgrounds=["skimage:rocket"],
                     per_background=3, cameras=FrameCameras(resolution=(64, 64), fov_deg=50.0, distance=(0.3, 0.4)),
                     seed=0)
    return can, fs.train + fs.heldout


def test_region_is_projected_inside_the_silhouette(can_frames):
    can, frames = can_frames
    region = TextureRegion(can, _mask_image(left=0.5))
    shares = []
    for f in frames:
        t = region(f.K, f.obj2cam)
        assert t.shape == f.mask.shape
        assert not bool(((t > 0.5) & (f.mask < 0.5)).any())  # never outside the object
        shares.append(float(t.sum() / f.mask.sum()))
    # half of the texture: part of the object on average, never more than all of it
    assert min(shares) < 0.95 and 0.1 < np.mean(shares) < 0.9


def test_a_whole_texture_mask_is_the_silhouette(can_frames):
    can, frames = can_frames
    region = TextureRegion(can, _mask_image(left=None))
    for f in frames:
        t = region(f.K, f.obj2cam)
        assert float(((t > 0.5) != (f.mask > 0.5)).float().mean()) < 0.01


def test_an_empty_mask_is_refused():
    with pytest.raises(ValueError, match="no pixel above 0.5"):
        TextureRegion(make_can(), _mask_image(left=0.0))


def test_optimize_scores_against_the_region(tmp_path: Path):
    scene_dir = tmp_path / "scene"
    scene_dir.mkdir()
    _mask_image(left=0.5).save(scene_dir / "label_half.png")
    tables = F.tiny_tables(frames={"resolution": [48, 48], "per_background": 1, "train_backgrounds": ["skimage:coffee"],
                                   "heldout_backgrounds": ["skimage:rocket"], "target_mask": "label_half.png"},
                           train={"max_seconds": 0.0, "steps": 20})  # a 20-step base field, not a 5 s one
    scene = F.write_scene(scene_dir, text=None, **{})
    import tomli_w

    scene.write_text(tomli_w.dumps(tables))
    out = tmp_path / "run"
    assert cli.main(["optimize", str(scene), "--out", str(out), "-q"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["scene"]["target"] == "label_half.png"
    assert 0.0 <= m["heldout"]["before"]["success_rate"] <= 1.0


@pytest.mark.parametrize("make,expect", [
    (lambda d: None, "not found"),
    (lambda d: _mask_image(left=0.0).save(d / "label_half.png"), "no pixel above 0.5"),
    (lambda d: (d / "label_half.png").write_text("not an image"), "not a readable image"),
])
def test_bad_target_masks_exit_2_before_any_work(tmp_path: Path, capsys, make, expect):
    scene_dir = tmp_path / "scene"
    scene_dir.mkdir()
    make(scene_dir)
    import tomli_w

    tables = F.tiny_tables()
    tables["frames"]["target_mask"] = "label_half.png"
    scene = scene_dir / "scene.toml"
    scene.write_text(tomli_w.dumps(tables))
    out = tmp_path / "run"
    assert cli.main(["optimize", str(scene), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "frames.target_mask" in err[0] and expect in err[0]
    assert not out.exists()


def test_the_change_is_budgeted_over_the_whole_object_not_only_the_target():
    """With a target region smaller than the object (a word on a label), the budget still measures the change
    over every object pixel: a target-only budget would leave the rest of the object free to change."""
    from dataclasses import replace

    from codesign.adapters.preprocessing import TaskOutput
    from codesign.fields.perturbation import PerturbationField
    from codesign.objectives import task_loss
    from codesign.optim.constraints import Budget
    from codesign.optim.problem import CodesignObjective, EOTSettings, ObjectiveFrames, ObjectiveRender
    from tests._fields_standin import AABB, Ball, make_frame

    class _Seg:
        task = "segmentation"

        def predict(self, x, out_size=None):
            z = x[:, 0] - 0.5
            return TaskOutput("segmentation", torch.sigmoid(z), torch.nn.functional.logsigmoid(z),
                              torch.nn.functional.logsigmoid(-z))

        def network_input(self, x):
            return x

    seen = []

    class _Record:
        weight = 1.0

        def __call__(self, inp):
            seen.append(float(inp.mask.sum()))
            return inp.after.sum() * 0.0

    frame = make_frame(48, 40, seed=0)
    half = frame.mask.clone()
    half[:, :24] = 0  # the target: the object's right half
    frame = replace(frame, target=half)
    obj = CodesignObjective(perturbation=PerturbationField(AABB), base=Ball(), frames=ObjectiveFrames([frame]),
                            estimator=_Seg(),
                            task_loss=lambda out, t: task_loss("bce", out, t), budget=Budget(rec=_Record()),
                            render=ObjectiveRender(AABB, {"n_samples": 16}), eot=EOTSettings(batch_frames=1))
    assert float(obj.variants[0].target.sum()) == float(half.sum())
    obj(0, torch.Generator().manual_seed(0))
    assert seen == [float((frame.mask > 0.5).sum())]


def test_text_detectors_are_scored_per_word():
    """regions = "db": every word of the target must be found on its own (a DB region box with IoU >= 0.5
    against the word's box, as text detection is scored); a region that merges two words, a region far taller
    than the word, or a missing word, is a failure."""
    from codesign.adapters.card import RegionSpec
    from codesign.adapters.preprocessing import TaskOutput
    from codesign.metrics import task_scores

    target = torch.zeros(1, 40, 60)
    target[0, 10:16, 5:25] = 1  # word 1
    target[0, 10:16, 35:55] = 1  # word 2
    target[0, 30:31, 5:6] = 1  # a speck of ornament: not a word

    def score(prob):
        out = TaskOutput("segmentation", prob, prob.clamp_min(1e-12).log(), (1 - prob).clamp_min(1e-12).log(),
                         regions=RegionSpec(0.3, 0.5, 0.0))
        return {k: float(v[0]) for k, v in task_scores(out, target).items()}

    found = torch.zeros(1, 40, 60)
    found[0, 10:16, 6:25] = 0.9
    found[0, 11:16, 35:54] = 0.9
    assert score(found) == {"success": 1.0, "mean_prob": 1.0, "iou": pytest.approx((114 / 120 + 95 / 120) / 2, abs=1e-4)}
    merged = found.clone()
    merged[0, 10:16, 25:35] = 0.9  # one region over both words
    s = score(merged)
    assert s["success"] == 0.0 and s["mean_prob"] == 0.0
    missing = found.clone()
    missing[0, :, 30:] = 0.0
    s = score(missing)
    assert s["success"] == 0.0 and s["mean_prob"] == 0.5
    faint = found * 0.45  # above the region threshold, below the box threshold: not kept
    assert score(faint)["mean_prob"] == 0.0
    fat = found.clone()
    fat[0, 4:22, 35:55] = 0.9  # a region three times the word's height
    assert score(fat)["mean_prob"] == 0.5


def test_word_boxes_grow_like_dbs_unclip():
    """A word's box grows by area x unclip / perimeter on every side, as DB grows the kernels it finds."""
    from codesign.adapters.card import RegionSpec
    from codesign.metrics import db_regions, word_boxes

    mask = torch.zeros(40, 60)
    mask[10:16, 5:25] = 1  # a 20 x 6 kernel: d = 120 * 1.6 / 52
    d = 120 * 1.6 / 52
    assert torch.allclose(word_boxes(mask, 1.6), torch.tensor([[5 - d, 10 - d, 25 + d, 16 + d]]))
    assert torch.allclose(db_regions(mask * 0.9, RegionSpec(0.3, 0.5, 1.6)), word_boxes(mask, 1.6))


def test_a_text_target_needs_a_text_detector(tmp_path: Path, capsys):
    import tomli_w

    tables = F.tiny_tables()
    tables["frames"]["target_mask"] = "text:3"  # the tiny scene's estimator is the toy segmenter
    scene = tmp_path / "scene.toml"
    scene.write_text(tomli_w.dumps(tables))
    assert cli.main(["optimize", str(scene), "--out", str(tmp_path / "run"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "frames.target_mask = 'text:3'" in err and "text detector card" in err
    tables["frames"]["target_mask"] = "text:zero"
    scene.write_text(tomli_w.dumps(tables))
    assert cli.main(["optimize", str(scene), "--out", str(tmp_path / "run"), "-q"]) == 2
    assert "use text:N with N >= 1" in capsys.readouterr().err
