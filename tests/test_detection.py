"""Detectors behind the card contract, gradients where a model is confidently wrong, one success criterion per task.

What a user relies on: a model whose probabilities sit at 1e-15 still gets a co-design step that raises them
(through logits tapped before an ONNX graph's own Sigmoid, or unclamped logs of probabilities); detector
outputs of every awkward kind (no boxes, zero scores, boxes outside the image, zero-area boxes) give a
finite loss and a well-defined step, NaN gives one clear error; a card that contradicts its model is refused
at load; and success is scored the same way everywhere.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import pytest
import torch
from torch import nn

from codesign.adapters.preprocessing import TaskOutput
from codesign.adapters.registry import load_estimator
from codesign.metrics import task_scores
from codesign.objectives import box_iou, boxes_from_masks, detection_loss, task_loss


def _card(folder: Path, body: str, net: str | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if net is not None:
        (folder / "net.py").write_text("import torch\n" + textwrap.dedent(net))
    path = folder / "card.toml"
    path.write_text(textwrap.dedent(body))
    return path


# ------------------------------------------------------------------------------------------ confidently wrong


class _Confident(nn.Module):
    """A 1x1 conv whose logits sit near -35 (p ≈ 6e-16) on any image, ending in its own Sigmoid."""

    def __init__(self, sigmoid: bool):
        super().__init__()
        self.conv = nn.Conv2d(3, 1, 1)
        with torch.no_grad():
            self.conv.weight.fill_(1.0)
            self.conv.bias.fill_(-36.5)
        self.sigmoid = sigmoid

    def forward(self, x):
        z = self.conv(x)
        return torch.sigmoid(z) if self.sigmoid else z


def _export(net: nn.Module, path: Path) -> None:
    torch.onnx.export(net, torch.rand(1, 3, 16, 16), str(path), opset_version=17, dynamo=False,
                      input_names=["image"], output_names=["prob"], dynamic_axes={"image": {0: "b"}, "prob": {0: "b"}})


def _step_raises(est, x: torch.Tensor) -> tuple[float, float, float]:
    """(p before, |grad|, p after) for one normalised gradient step on the BCE task loss inside the whole image."""
    x = x.clone().requires_grad_(True)
    target = torch.ones(1, x.shape[2], x.shape[3])
    out = est.predict(x)
    loss = task_loss("bce", out, target)
    (g,) = torch.autograd.grad(loss, x)
    with torch.no_grad():
        p_after = est(x - g / g.abs().max().clamp_min(1e-30)).mean()
    return float(out.prob.mean()), float(g.abs().sum()), float(p_after)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_onnx_graph_ending_in_sigmoid_taps_its_logits(tmp_path: Path):
    _export(_Confident(sigmoid=True).eval(), tmp_path / "m.onnx")
    card = _card(tmp_path, """
        [estimator]
        kind = "onnx"
        path = "m.onnx"
        task = "segmentation"
        [input]
        size = [16, 16]
        [output]
        activation = "sigmoid"
        tap = true
    """)
    est = load_estimator(card)
    assert any("tapped the logits" in r for r in est.repairs)
    x = torch.full((1, 3, 16, 16), 0.5)
    out = est.predict(x)
    # The log-probability is the log-sigmoid of the logits (-35), where float32 probabilities are 6e-16.
    assert float(out.prob.max()) < 1e-14
    assert abs(float(out.logp.mean()) - (-35.0)) < 1e-3
    p0, grad, p1 = _step_raises(est, x)
    assert grad > 0 and p1 > 10 * p0


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_tap_on_a_graph_without_a_final_activation_is_refused(tmp_path: Path):
    _export(_Confident(sigmoid=False).eval(), tmp_path / "m.onnx")
    card = _card(tmp_path, """
        [estimator]
        kind = "onnx"
        path = "m.onnx"
        task = "segmentation"
        [input]
        size = [16, 16]
        [output]
        tap = true
    """)
    with pytest.raises(ValueError, match=r"output\.tap = true but output 'prob' comes from a Add node|comes from a Conv node"):
        load_estimator(card)


def test_probabilities_only_still_give_a_gradient_at_1e_15(tmp_path: Path):
    """activation = "none": the model hands out probabilities of 6e-16; log p is not clamped at 1e-7."""
    card = _card(tmp_path, """
        [estimator]
        kind = "python"
        entry = "net:make"
        task = "segmentation"
        [input]
        size = [16, 16]
        [output]
        activation = "none"
    """, net="""
        def make(card):
            return lambda x: torch.sigmoid(x[:, :1] + x[:, 1:2] + x[:, 2:3] - 36.5)
    """)
    est = load_estimator(card)
    p0, grad, p1 = _step_raises(est, torch.full((1, 3, 16, 16), 0.5))
    assert p0 < 1e-14 and grad > 0 and p1 > 10 * p0


def test_log_space_losses_match_the_probability_formulas_where_both_are_exact():
    z = torch.linspace(-6, 6, 50).reshape(1, 5, 10)
    t = (torch.rand(1, 5, 10, generator=torch.Generator().manual_seed(0)) > 0.5).float()
    out = TaskOutput("segmentation", torch.sigmoid(z), torch.nn.functional.logsigmoid(z),
                     torch.nn.functional.logsigmoid(-z))
    assert torch.allclose(task_loss("bce", out, t), task_loss("bce", torch.sigmoid(z), t), atol=1e-5)


# ------------------------------------------------------------------------------------------ detection loss


def _det_out(boxes: torch.Tensor, logits: torch.Tensor) -> TaskOutput:
    return TaskOutput("detection", torch.sigmoid(logits), torch.nn.functional.logsigmoid(logits),
                      torch.nn.functional.logsigmoid(-logits), boxes=boxes)


def _mask(b: int = 1, h: int = 32, w: int = 32, box=(8, 8, 20, 24)) -> torch.Tensor:
    m = torch.zeros(b, h, w)
    x1, y1, x2, y2 = box
    m[:, y1:y2, x1:x2] = 1
    return m


def test_boxes_from_masks_and_iou():
    gt, ok = boxes_from_masks(_mask())
    assert gt.tolist() == [[8.0, 8.0, 20.0, 24.0]] and ok.tolist() == [True]
    iou = box_iou(torch.tensor([[[8.0, 8, 20, 24], [14, 8, 26, 24], [40, 40, 50, 50], [10, 10, 10, 20]]]), gt)
    assert torch.allclose(iou, torch.tensor([[1.0, 6 * 16 / (2 * 12 * 16 - 6 * 16), 0.0, 0.0]]))
    _, ok = boxes_from_masks(_mask(box=(3, 3, 6, 30)), min_size=4)
    assert ok.tolist() == [False]  # 3 px wide


def test_detection_loss_raises_the_score_of_the_overlapping_box():
    boxes = torch.tensor([[[8.0, 8, 20, 24], [0, 0, 4, 4]]], requires_grad=True)
    logits = torch.tensor([[-30.0, 5.0]], requires_grad=True)  # the right box is confidently rejected
    loss = detection_loss(_det_out(boxes, logits), _mask())
    loss.backward()
    assert torch.isfinite(loss) and float(loss) > 20
    assert float(logits.grad[0, 0]) < -0.5  # descent raises the overlapping box's score ...
    assert abs(float(logits.grad[0, 1])) < 1e-20  # ... and a confident box elsewhere neither counts nor drowns it


def test_detection_loss_moves_boxes_towards_the_object_while_none_overlaps_enough():
    boxes = torch.tensor([[[14.0, 8, 26, 24]]], requires_grad=True)  # IoU 0.33 < 0.5
    logits = torch.tensor([[3.0]], requires_grad=True)
    detection_loss(_det_out(boxes, logits), _mask()).backward()
    assert float(boxes.grad[0, 0, 0]) > 0 and float(boxes.grad[0, 0, 2]) > 0  # descent moves x1, x2 left


@pytest.mark.parametrize("case", ["no_boxes", "zero_scores", "outside", "degenerate"])
def test_detection_loss_hard_cases_stay_finite(case: str):
    m = _mask(b=2)
    if case == "no_boxes":
        boxes, logits = torch.zeros(2, 0, 4), torch.zeros(2, 0)
        out = _det_out(boxes.requires_grad_(), logits.requires_grad_())
    elif case == "zero_scores":  # probabilities exactly 0 (a model that outputs probabilities)
        boxes = torch.tensor([[[8.0, 8, 20, 24]]]).repeat(2, 1, 1).requires_grad_()
        p = torch.zeros(2, 1, requires_grad=True)
        from codesign.adapters.preprocessing import safe_log

        out = TaskOutput("detection", p, safe_log(p), torch.log1p(-p), boxes=boxes)
        logits = p
    elif case == "outside":
        boxes = torch.tensor([[[-500.0, -500, -400, -400], [900, 900, 1200, 1300]]]).repeat(2, 1, 1).requires_grad_()
        logits = torch.zeros(2, 2, requires_grad=True)
        out = _det_out(boxes, logits)
    else:
        boxes = torch.tensor([[[10.0, 10, 10, 10], [20, 20, 5, 5]]]).repeat(2, 1, 1).requires_grad_()
        logits = torch.zeros(2, 2, requires_grad=True)
        out = _det_out(boxes, logits)
    loss = detection_loss(out, m)
    loss.backward()
    assert torch.isfinite(loss)
    for t in (boxes, logits):
        assert t.grad is None or bool(torch.isfinite(t.grad).all())
    # an image without an object contributes nothing
    assert float(detection_loss(out, torch.zeros(2, 32, 32))) == 0.0


def test_task_scores_detection_needs_overlap_and_threshold():
    boxes = torch.tensor([[[8.0, 8, 20, 24]], [[8.0, 8, 20, 24]], [[30.0, 0, 32, 2]]])
    probs = torch.tensor([[0.9], [0.4], [0.99]])
    out = TaskOutput("detection", probs, probs.log(), (1 - probs).log(), boxes=boxes, threshold=0.5)
    sc = task_scores(out, _mask(b=3))
    assert sc["success"].tolist() == [1.0, 0.0, 0.0]  # hit; score below threshold; no overlap
    assert torch.allclose(sc["mean_prob"], torch.tensor([0.9, 0.4, 0.0]))
    assert torch.allclose(sc["iou"], torch.tensor([1.0, 0.0, 0.0]))


def test_task_scores_segmentation_and_classification():
    m = _mask()
    seg = TaskOutput("segmentation", m.clone(), m.clamp_min(1e-6).log(), None)
    assert task_scores(seg, m)["success"].tolist() == [1.0]
    cls = TaskOutput("classification", torch.tensor([[0.2, 0.8], [0.9, 0.1]]), torch.zeros(2, 2), None, target=1)
    assert task_scores(cls, torch.zeros(2, 4, 4))["success"].tolist() == [1.0, 0.0]


# ------------------------------------------------------------------------------------------ detection cards

_DET_NET = """
    def make(card):
        def net(x):
            b = x.shape[0]
            boxes = torch.tensor([[4.0, 4.0, 12.0, 12.0], [0.0, 0.0, 16.0, 16.0]]).expand(b, 2, 4) * (1 + 0 * x.mean())
            scores = torch.stack([x.mean((1, 2, 3)) * 0 - 2.0, x.mean((1, 2, 3)) * 0 + 1.0], 1)[..., None]
            scores = torch.cat([scores, -scores], -1)
            return {BOXES}, scores
        return net
"""


def _det_card(tmp: Path, output: str, boxes_expr: str = "boxes", size: str = "[16, 16]") -> Path:
    return _card(tmp, f"""
        [estimator]
        kind = "python"
        entry = "net:make"
        task = "detection"
        [input]
        size = {size}
        [output]
        {output}
    """, net=_DET_NET.replace("{BOXES}", boxes_expr))


def test_detection_card_boxes_scaled_to_the_image(tmp_path: Path):
    est = load_estimator(_det_card(tmp_path, 'boxes = 0\nscores = 1\nchannel = 1'))
    out = est.predict(torch.rand(2, 3, 32, 48))  # the adapter resized it to 16x16
    assert out.boxes.shape == (2, 2, 4) and out.prob.shape == (2, 2)
    assert out.boxes[0, 0].tolist() == [12.0, 8.0, 36.0, 24.0]  # x scaled by 3, y by 2
    assert torch.allclose(out.prob[0], torch.sigmoid(torch.tensor([2.0, -1.0])))  # class 1 = -class 0


def test_detection_card_formats_and_units(tmp_path: Path):
    est = load_estimator(_det_card(tmp_path / "a", 'boxes = 0\nscores = 1\nbox_format = "cxcywh"\nbox_units = "normalized"',
                                   boxes_expr="boxes / 16"))
    out = est.predict(torch.rand(1, 3, 16, 16))
    # cx, cy, w, h = 0.25, 0.25, 0.75, 0.75 of the image -> xyxy pixels
    assert torch.allclose(out.boxes[0, 0], torch.tensor([-2.0, -2.0, 10.0, 10.0]))


@pytest.mark.parametrize("output,expect", [
    ('scores = 1', "needs output.boxes"),
    ('boxes = 0\nscores = 1\nchannel = 2', "output.channel = 2 but the model has 2 classes"),
    ('boxes = 0\nscores = 1\ndecoded = false', "decoded = false"),
    ('boxes = 0\nscores = 0', "name the same output"),
    ('boxes = 0\nscores = 1\nthreshold = 1.5', "output.threshold must lie in (0, 1)"),
])
def test_detection_card_errors(tmp_path: Path, output: str, expect: str):
    with pytest.raises(ValueError) as e:
        load_estimator(_det_card(tmp_path, output))
    msg = str(e.value)
    assert "card.toml" in msg and expect in msg and "\n" not in msg


def test_box_format_contradicted_by_the_outputs_is_refused_at_load(tmp_path: Path):
    # The model writes (x2, y2, x1, y1): every probe box has x2 < x1 for a card that says xyxy.
    with pytest.raises(ValueError, match="contradict output.box_format = 'xyxy'"):
        load_estimator(_det_card(tmp_path, 'boxes = 0\nscores = 1', boxes_expr="boxes.flip(-1)"))


def test_nan_boxes_are_one_clear_error(tmp_path: Path):
    net = _DET_NET.replace("{BOXES}", "boxes * (x.std() > 0).float() / (x.std() > 0).float()")
    est = load_estimator(_card(tmp_path / "nan", """
        [estimator]
        kind = "python"
        entry = "net:make"
        task = "detection"
        [input]
        size = [16, 16]
        [output]
        boxes = 0
        scores = 1
    """, net=net))
    with pytest.raises(ValueError, match=r"boxes output tensor \(1, 2, 4\) has 8 NaN/inf"):
        est(torch.full((1, 3, 16, 16), 0.5))  # constant image: 0 / 0


def test_missing_package_names_the_install_line(tmp_path: Path):
    card = _card(tmp_path, """
        [estimator]
        kind = "onnx"
        package = "no_such_package_codesign_test"
        install = "pip install 'codesign[realmodels]'"
        path = "models/m.onnx"
        task = "segmentation"
        [input]
        size = [16, 16]
    """)
    with pytest.raises(ValueError, match=r"estimator\.package = 'no_such_package_codesign_test' is not installed; "
                                         r"pip install 'codesign\[realmodels\]' brings it"):
        load_estimator(card)


def test_co_design_skips_frames_whose_box_is_under_4_px_and_refuses_when_all_are():
    from codesign.fields.perturbation import PerturbationField
    from codesign.optim.constraints import Budget
    from codesign.optim.problem import CodesignObjective, ObjectiveFrames, ObjectiveRender
    from tests._fields_standin import AABB, Ball, make_frame

    class _Det:
        task = "detection"

        def predict(self, x):
            b = x.shape[0]
            logits = x.mean((1, 2, 3))[:, None] - 0.5
            boxes = torch.tensor([[10.0, 10.0, 30.0, 30.0]]).expand(b, 1, 4)
            return TaskOutput("detection", torch.sigmoid(logits), torch.nn.functional.logsigmoid(logits),
                              torch.nn.functional.logsigmoid(-logits), boxes=boxes)

    near = make_frame(48, 40, z=-1.2, seed=0)  # the ball spans ~20 px
    far = make_frame(48, 40, z=-8.0, seed=1)  # ~3 px: too small for a detector's box
    kw = dict(base=Ball(), estimator=_Det(), task_loss=lambda out, t: detection_loss(out, t), budget=Budget(),
              render=ObjectiveRender(AABB, {"n_samples": 32}))
    with pytest.warns(UserWarning, match=r"1 optimisation frame\(s\) skipped: the object's box is under 4 px \(standin1\)"):
        obj = CodesignObjective(perturbation=PerturbationField(AABB), frames=ObjectiveFrames([near, far]), **kw)
    assert [v.frame.name for v in obj.variants] == ["standin0"]
    loss, logs = obj(0, torch.Generator().manual_seed(0))
    assert torch.isfinite(loss) and "train_success" in logs
    with pytest.raises(ValueError, match="every optimisation frame is empty or too small"), pytest.warns(UserWarning):
        CodesignObjective(perturbation=PerturbationField(AABB), frames=ObjectiveFrames([far]), **kw)
