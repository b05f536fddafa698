"""Estimators that read a crop around the object ([input] crop = "object"): what they see, and their outputs
mapped back to the whole frame."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
import torch

from codesign.adapters.registry import load_estimator
from codesign.adapters.crop import crop_windows


def _card(folder: Path, task: str, net: str, input_extra: str, output: str = "") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "net.py").write_text("import torch\n" + textwrap.dedent(net))
    (folder / "card.toml").write_text(textwrap.dedent(f"""
        [estimator]
        kind = "python"
        entry = "net:make"
        task = "{task}"
        [input]
        {input_extra}
        [output]
        {output}
    """))
    return folder / "card.toml"


def _scene(h: int = 96, w: int = 128):
    """A grey frame with a small red square (the object) and its box."""
    img = torch.full((1, 3, h, w), 0.5)
    img[:, :, 60:76, 90:106] = torch.tensor([0.9, 0.1, 0.1])[:, None, None]
    return img, torch.tensor([[90.0, 60.0, 106.0, 76.0]])


REDNESS = """
    def make(card):
        def net(x):
            r = (x[:, 0] - x[:, 1]).mean((1, 2))
            return torch.stack([-8 * r, 8 * r - 1.0], 1)  # class 1: 'red thing' when the input is mostly red
        return net
"""


def test_a_classifier_fed_a_crop_sees_the_object_not_the_frame(tmp_path: Path):
    img, box = _scene()
    whole = load_estimator(_card(tmp_path / "a", "classification", REDNESS, "size = [32, 32]", "channel = 1"))
    crop = load_estimator(_card(tmp_path / "b", "classification", REDNESS, 'size = [32, 32]\ncrop = "object"\ncrop_scale = 1.2',
                                "channel = 1"))
    assert crop.crops and not whole.crops
    assert float(whole(img)[0, 1]) < 0.5  # the red square is 2 % of the frame
    p = crop.predict(img, boxes=box).prob
    assert float(p[0, 1]) > 0.5
    x = img.clone().requires_grad_(True)
    crop.predict(x, boxes=box).logp[0, 1].backward()
    g = x.grad.abs().sum((0, 1))
    assert float(g[60:76, 90:106].sum()) > 0 and float(g[:40, :60].sum()) == 0.0  # only the crop gets a gradient
    with pytest.raises(ValueError, match="pass the object's boxes"):
        crop.predict(img)


PERPIXEL = """
    def make(card):
        return lambda x: 20 * (x[:, :1] - x[:, 1:2] - 0.3)   # logits: red pixels
"""


def test_a_segmenter_on_crops_maps_its_output_back_into_the_frame(tmp_path: Path):
    img, box = _scene()
    full = load_estimator(_card(tmp_path / "a", "segmentation", PERPIXEL, "multiple_of = 8"))
    crop = load_estimator(_card(tmp_path / "b", "segmentation", PERPIXEL, 'multiple_of = 8\ncrop = "object"'))
    a = full(img)[0]
    out = crop.predict(img, boxes=box)
    b = out.prob[0]
    assert b.shape == a.shape
    win = crop_windows(box, 1.5)[0].round().long().tolist()
    inner = (slice(win[1] + 2, win[3] - 2), slice(win[0] + 2, win[2] - 2))
    assert float((a[inner] - b[inner]).abs().max()) < 0.15  # the same map inside the window (resampled)
    assert float(b[:, : win[0] - 1].max()) == 0.0 and float(b[: win[1] - 1].max()) == 0.0  # nothing outside it
    assert float(((b > 0.5) & (a > 0.5)).sum() / (a > 0.5).sum()) > 0.9


BOXER = """
    def make(card):
        def net(x):
            b, _, h, w = x.shape
            box = torch.tensor([w / 4, h / 4, 3 * w / 4, 3 * h / 4], dtype=x.dtype).expand(b, 1, 4) + 0 * x.mean()
            return box, torch.full((b, 1), 3.0) + 0 * x.mean()
        return net
"""


def test_detector_boxes_on_crops_come_back_in_frame_pixels(tmp_path: Path):
    img, box = _scene()
    est = load_estimator(_card(tmp_path, "detection", BOXER, 'size = [64, 64]\ncrop = "object"\ncrop_scale = 2.0',
                               "boxes = 0\nscores = 1"))
    out = est.predict(img, boxes=box)
    win = crop_windows(box, 2.0)[0]  # a 32 px window centred on the square
    side = float(win[2] - win[0])
    expect = torch.tensor([win[0] + side / 4, win[1] + side / 4, win[0] + 3 * side / 4, win[1] + 3 * side / 4])
    assert torch.allclose(out.boxes[0, 0], expect, atol=1e-4)
    assert torch.allclose(out.boxes[0, 0], box[0], atol=1e-4)  # the centre half of a 2x window is the box


def test_crop_scale_below_one_is_refused(tmp_path: Path):
    with pytest.raises(ValueError, match="input.crop_scale must be >= 1"):
        load_estimator(_card(tmp_path, "classification", REDNESS, 'size = [32, 32]\ncrop = "object"\ncrop_scale = 0.5',
                             "channel = 1"))


def test_co_design_feeds_a_cropping_classifier_the_object_box(tmp_path: Path):
    from codesign.fields.perturbation import PerturbationField
    from codesign.objectives import task_loss
    from codesign.optim.constraints import Budget
    from codesign.optim.problem import CodesignObjective, EOTSettings, ObjectiveFrames, ObjectiveRender
    from tests._fields_standin import AABB, Ball, make_frame

    est = load_estimator(_card(tmp_path, "classification", REDNESS, 'size = [32, 32]\ncrop = "object"', "channel = 1"))
    frames = [make_frame(64, 48, shift_x=s, seed=i) for i, s in enumerate((-0.2, 0.2))]
    pert = PerturbationField(AABB)
    obj = CodesignObjective(perturbation=pert, base=Ball(), frames=ObjectiveFrames(frames), estimator=est,
                            task_loss=lambda out, t: task_loss("ce", out, 1), budget=Budget(),
                            render=ObjectiveRender(AABB, {"n_samples": 16}), eot=EOTSettings(batch_frames=2))
    boxes = [v.object_box.tolist() for v in obj.variants]
    assert (boxes[0][0] + boxes[0][2]) / 2 < 32 < (boxes[1][0] + boxes[1][2]) / 2  # each frame's own object box (the ball left, then right of centre)
    loss, logs = obj(0, torch.Generator().manual_seed(0))
    loss.backward()
    grads = [p.grad for p in pert.parameters() if p.grad is not None]
    assert torch.isfinite(loss) and grads and any(float(g.abs().sum()) > 0 for g in grads)


def test_on_crops_the_false_positive_term_does_not_shrink_with_the_frame(tmp_path: Path):
    """A segmenter read on a crop: BCE's false-positive term averages over the pixels the model read, so the
    same object in a 4x larger frame gets the same loss (it was diluted by the frame's area)."""
    from codesign.objectives import task_loss

    est = load_estimator(_card(tmp_path, "segmentation", PERPIXEL, 'multiple_of = 8\ncrop = "object"'))
    losses = []
    for h, w in [(96, 128), (192, 256)]:
        img = torch.full((1, 3, h, w), 0.5)
        img[:, :, 60:76, 90:106] = torch.tensor([0.9, 0.1, 0.1])[:, None, None]
        img[:, :, 56:60, 90:106] = torch.tensor([0.9, 0.1, 0.1])[:, None, None]  # a false positive next to it
        target = torch.zeros(1, h, w)
        target[:, 60:76, 90:106] = 1.0
        out = est.predict(img, boxes=torch.tensor([[90.0, 56.0, 106.0, 76.0]]))
        assert out.valid is not None and int(out.valid.sum()) < h * w
        losses.append(float(task_loss("bce", out, target)))
    assert losses[0] > 0.5  # the false positive costs
    assert abs(losses[0] - losses[1]) < 1e-3 * losses[0]


def test_co_design_on_crops_reads_a_window_of_the_same_size_whatever_the_frame(tmp_path: Path):
    """optimize.crop_scale with the geometry cache: each variant is cut once to a window around its object, so
    a step composites and reads the same pixels in a 64x48 and a 256x192 frame, and the window is the frame's
    own composite (the shifted box renders where the frame's did)."""
    from codesign.fields.perturbation import PerturbationField
    from codesign.objectives import task_loss
    from codesign.optim.constraints import Budget
    from codesign.optim.problem import CodesignObjective, EOTSettings, ObjectiveFrames, ObjectiveRender
    from tests._fields_standin import AABB, Ball, make_frame

    est = load_estimator(_card(tmp_path, "segmentation", PERPIXEL, "multiple_of = 8"))
    seen, run = [], est.run_network
    est.run_network = lambda x: (seen.append(tuple(x.shape[-2:])), run(x))[1]
    sides = []
    for w, h in [(64, 48), (256, 192)]:
        frames = [make_frame(w, h, shift_x=0.1, seed=1)]
        obj = CodesignObjective(perturbation=PerturbationField(AABB), base=Ball(), frames=ObjectiveFrames(frames),
                                estimator=est,
                                task_loss=lambda out, t: task_loss("bce", out, t), budget=Budget(),
                                render=ObjectiveRender(AABB, {"n_samples": 16}, crop_scale=1.5),
                                eot=EOTSettings(batch_frames=1))
        var = obj.variants[0]
        assert obj.window and var.window is not None and var.before.shape[:2] == (obj.window, obj.window)
        full = make_frame(w, h, shift_x=0.1, seed=1)
        assert torch.equal(var.target, (full.mask > 0.5).float()[var.window.slices])
        again = var.cache.render(lambda x: torch.zeros_like(x)).image
        assert torch.allclose(again, var.before)
        loss, _ = obj(0, torch.Generator().manual_seed(0))
        loss.backward()
        assert torch.isfinite(loss)
        sides.append(obj.window)
    assert sides[0] == sides[1] == 32  # 1.5 x the ball's ~20 px box, rounded up to a multiple of 8
    assert seen == [(32, 32), (32, 32)]  # the network read the window, not the frame


def test_frames_larger_than_the_network_input_reach_it_resized_exactly(tmp_path: Path):
    """A fixed-size estimator on 128x96 frames (input 32x32): a step feeds it resize(before) + the resized
    change over the rendered box, which equals the card's resize of the whole composite; the segmentation loss
    is taken at the network's size."""
    from codesign.fields.perturbation import PerturbationField, PerturbationGrid
    from codesign.objectives import task_loss
    from codesign.optim.constraints import Budget
    from codesign.optim.problem import CodesignObjective, EOTSettings, ObjectiveFrames, ObjectiveRender
    from tests._fields_standin import AABB, Ball, make_frame

    est = load_estimator(_card(tmp_path, "segmentation", PERPIXEL, "size = [32, 32]"))
    seen, predict = [], est.predict
    est.predict = lambda x, **kw: (seen.append(x.detach().clone()), predict(x, **kw))[1]
    pert = PerturbationField(AABB, grid=PerturbationGrid(decoder="linear", base_resolution=4, levels=2))
    with torch.no_grad():
        for g in pert.grids:
            g.copy_(torch.randn(g.shape, generator=torch.Generator().manual_seed(5)))
    shapes = []
    obj = CodesignObjective(perturbation=pert, base=Ball(),
                            frames=ObjectiveFrames([make_frame(128, 96, shift_x=0.1, seed=1)]),
                            estimator=est, task_loss=lambda out, t: (shapes.append(tuple(t.shape)), task_loss("bce", out, t))[1],
                            budget=Budget(), render=ObjectiveRender(AABB, {"n_samples": 16}),
                            eot=EOTSettings(batch_frames=1))
    assert obj.resize_ops is not None
    loss, _ = obj(0, torch.Generator().manual_seed(0))
    loss.backward()
    composite = obj.variants[0].cache.render(pert.delta_rgb).image.detach()
    expect = est.network_input(composite.permute(2, 0, 1)[None])
    torch.testing.assert_close(seen[0], expect, atol=1e-5, rtol=0)
    assert shapes == [(1, 32, 32)]
    assert any(float(g.grad.abs().sum()) > 0 for g in pert.grids)


def test_the_budget_reads_the_same_pixels_from_the_render_box_as_from_the_frame():
    """The change is measured on the object's box cut from each render's patch (no frame-sized gradient): the
    same tensors crop_to_masks cuts from the whole composites."""
    from codesign.fields.perturbation import PerturbationField, PerturbationGrid
    from codesign.optim.problem import (CodesignObjective, EOTSettings, ObjectiveFrames, ObjectiveRender, _budget_crops,
                                       crop_to_masks)
    from codesign.optim.constraints import Budget
    from tests._fields_standin import AABB, Ball, make_frame

    pert = PerturbationField(AABB, grid=PerturbationGrid(decoder="linear", base_resolution=4, levels=2))
    with torch.no_grad():
        for g in pert.grids:
            g.copy_(torch.randn(g.shape, generator=torch.Generator().manual_seed(2)))
    frames = [make_frame(96, 64, shift_x=s, seed=i) for i, s in enumerate((-0.3, 0.2))]
    obj = CodesignObjective(perturbation=pert, base=Ball(), frames=ObjectiveFrames(frames), estimator=lambda x: x[:, 0],
                            task_loss=lambda o, t: o.mean(), budget=Budget(),
                            render=ObjectiveRender(AABB, {"n_samples": 16}), eot=EOTSettings(batch_frames=2))
    gen = torch.Generator().manual_seed(0)
    renders = [obj._render(v, gen) for v in obj.variants]
    got = _budget_crops(obj.variants, [r[1] for r in renders])
    ref = crop_to_masks(torch.stack([v.before for v in obj.variants]), torch.stack([r[0] for r in renders]),
                        torch.stack([v.silhouette for v in obj.variants]))
    assert got is not None
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b)
