"""One way to do each thing (issue #25 item 9): IoU, PSNR and PNG encoding each have one implementation that
every caller uses, with one convention."""

from __future__ import annotations

import io
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

REPO = Path(__file__).resolve().parents[1]


def test_crosscheck_mask_iou_is_metrics_iou_with_its_empty_convention():
    from codesign.crosscheck.compare import mask_iou
    from codesign.metrics import iou

    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        prob, mask = torch.rand(2, 9, 7, generator=g), (torch.rand(9, 7, generator=g) > 0.6).float()
        assert mask_iou(prob[0], mask) == pytest.approx(float(iou(prob[:1], mask[None])[0]), abs=1e-7)
        assert mask_iou(prob[0], mask, threshold=0.8) == pytest.approx(float(iou(prob[:1], mask[None], 0.8)[0]), abs=1e-7)
    empty = torch.zeros(4, 4)
    assert mask_iou(empty, empty) == 1.0 == float(iou(empty[None], empty[None])[0])  # both empty: 1
    assert mask_iou(torch.ones(4, 4), empty) == 0.0


def test_make_zoo_scores_with_metrics_iou():
    """estimators/make_zoo.py's per-frame IoU is codesign.metrics.iou of the net's sigmoid."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_zoo", REPO / "estimators" / "make_zoo.py")
    mz = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mz)
    from codesign.metrics import iou

    net = torch.nn.Conv2d(3, 1, 3, padding=1)
    rng = np.random.default_rng(0)
    data = {"images": rng.integers(0, 256, (3, 16, 16, 3), dtype=np.uint8),
            "masks": (rng.random((3, 16, 16)) > 0.5).astype(np.uint8)}
    with torch.no_grad():
        p = torch.sigmoid(net(torch.from_numpy(data["images"]).float().permute(0, 3, 1, 2) / 255.0))[:, 0]
    np.testing.assert_allclose(mz.iou_of(net, data), iou(p, torch.from_numpy(data["masks"]).float()).numpy())


def test_one_psnr_everywhere():
    """evaluation.psnr is the PSNR of pose evaluation, the fidelity check and bench_mitsuba; 100 dB when equal."""
    import codesign.pose
    from codesign.crosscheck.compare import fidelity
    from codesign.evaluation import PSNR_MAX, psnr

    assert codesign.pose.psnr is psnr
    assert "def _psnr" not in (REPO / "benchmarks" / "bench_mitsuba.py").read_text()
    g = torch.Generator().manual_seed(1)
    a = torch.rand(16, 16, 3, generator=g)
    b = (a + 0.05 * torch.randn(16, 16, 3, generator=g)).clamp(0, 1)
    alpha = torch.zeros(16, 16)
    alpha[3:12, 2:14] = 1.0
    f = fidelity(a, alpha, b, alpha)
    assert f["psnr"] == psnr(a, b, alpha) == psnr(a, b, alpha > 0.5)
    assert fidelity(a, alpha, a, alpha)["psnr"] == PSNR_MAX == psnr(a, a)
    assert math.isnan(psnr(a, torch.full_like(a, float("nan"))))
    with pytest.raises(ValueError, match="no pixel"):
        psnr(a, b, torch.zeros(16, 16))


def test_psnr_of_a_default_scene_sized_render_agrees_with_the_former_float32_formula():
    """The base field's reported figure (psnr_object of 128x128 views at ~29 dB) moves by float noise only:
    the former implementation was -10 log10(max(mean((a - b)^2) in float32, 1e-10))."""
    from codesign.evaluation import psnr

    g = torch.Generator().manual_seed(2)
    gt = torch.round(torch.rand(128, 128, 3, generator=g) * 255) / 255
    pred = (gt + 0.035 * torch.randn(128, 128, 3, generator=g)).clamp(0, 1)
    mask = torch.zeros(128, 128)
    mask[20:110, 30:100] = 1.0
    for m in (mask, None):
        err = (pred.float() - gt.float()) ** 2
        mse = float(err[m > 0.5].mean()) if m is not None else float(err.mean())
        old = -10.0 * math.log10(max(mse, 1e-10))
        assert 25.0 < old < 35.0
        assert abs(psnr(pred, gt, m) - old) < 1e-4


@pytest.mark.parametrize("kind", ["float_rgb", "float_grey", "uint8", "uint16", "pil"])
def test_encode_png_round_trip(kind):
    from codesign.io import encode_png

    g = torch.Generator().manual_seed(3)
    x = torch.rand(5, 6, 3, generator=g)
    match kind:
        case "float_rgb":
            img, want = x, np.rint(x.numpy().astype(np.float64) * 255).astype(np.uint8)
        case "float_grey":
            img, want = x[..., 0] * 1.5 - 0.2, np.rint(np.clip(x[..., 0].numpy() * 1.5 - 0.2, 0, 1) * 255).astype(np.uint8)
        case "uint8":
            img = want = (x.numpy() * 255).astype(np.uint8)
        case "uint16":
            img = want = (x[..., 0].numpy() * 60000).astype(np.uint16)
        case "pil":
            want = (x.numpy() * 255).astype(np.uint8)
            img = Image.fromarray(want)
    back = np.asarray(Image.open(io.BytesIO(encode_png(img))))
    np.testing.assert_array_equal(back, want)


def test_encode_png_refuses_non_finite_and_bad_shapes():
    from codesign.io import encode_png

    bad = torch.zeros(3, 3, 3)
    bad[1, 1, 1] = float("inf")
    with pytest.raises(ValueError, match="background of frame 'x' contains NaN or inf"):
        encode_png(bad, "background of frame 'x'")
    with pytest.raises(ValueError, match="shape"):
        encode_png(torch.zeros(3, 3, 2))


def test_png_is_encoded_in_one_place():
    """No module of the package encodes a PNG itself: codesign.io.encode_png does (matplotlib figures aside)."""
    offenders = []
    for path in sorted((REPO / "codesign").rglob("*.py")):
        text = path.read_text()
        if path.name == "io.py" and path.parent.name == "codesign":
            continue
        if re.search(r"""format\s*=\s*["']PNG["']""", text) or re.search(r"def _(encode_)?png(_bytes)?\(", text):
            offenders.append(str(path.relative_to(REPO)))
    assert not offenders, offenders
