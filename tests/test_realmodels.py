"""Real pretrained models from PyPI (optional extra ``realmodels``): PaddleOCR's text detector and text-angle
classifier, shipped inside ``rapidocr==3.10.0``, through the ordinary ONNX path (repair, onnx2torch,
onnxruntime parity at load). Skipped when rapidocr is not installed."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

if importlib.util.find_spec("rapidocr") is None:
    pytest.skip("rapidocr is not installed (pip install 'codesign[realmodels]')", allow_module_level=True)

from PIL import Image, ImageDraw, ImageFont

from codesign.adapters.registry import load_estimator

REPO = Path(__file__).resolve().parents[1]
DET_CARD = REPO / "estimators" / "ppocr_det" / "card.toml"
CLS_CARD = REPO / "estimators" / "ppocr_cls" / "card.toml"
FONT = Path("/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf")
PAPER, INK = (235, 232, 225), (20, 20, 30)
LINES = ["Hello world", "CODESIGN 2024", "text detector"]

# onnx2torch's Slice converter (the classifier's flatten) warns on every forward pass; the result is correct
# (codesign.adapters.onnx filters it at import, which pytest's per-test warning capture undoes).
pytestmark = pytest.mark.filterwarnings("ignore:Using a non-tuple sequence for multidimensional indexing:UserWarning")


def _font(size: int):
    return ImageFont.truetype(str(FONT), size) if FONT.is_file() else ImageFont.load_default(size=size)


def _to_tensor(im: Image.Image) -> torch.Tensor:
    return torch.from_numpy(np.asarray(im, dtype=np.float32) / 255.0).permute(2, 0, 1)[None].contiguous()


def _page(width: int = 320, height: int = 240, size: int = 22) -> tuple[torch.Tensor, list[tuple[int, int, int, int]]]:
    """Dark text lines on light paper, sRGB [0, 1] (1, 3, H, W), and each line's ink bounding box (x0, y0, x1, y1)."""
    im = Image.new("RGB", (width, height), PAPER)
    draw, font, boxes = ImageDraw.Draw(im), _font(size), []
    y = size // 2
    for text in LINES:
        draw.text((width // 12, y), text, fill=INK, font=font)
        boxes.append(draw.textbbox((width // 12, y), text, font=font))
        y += int(size * 1.8)
    return _to_tensor(im), boxes


def _db_kernel(box: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
    """The box shrunk as DB labels text for its probability map: inset by D = A (1 - 0.4^2) / L (DB's shrink
    ratio 0.4; A area, L perimeter). DB's map marks this kernel, and its post-process grows it back (unclip)."""
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    d = int(round(w * h * (1 - 0.4**2) / (2 * (w + h))))
    return x0 + d, y0 + d, x1 - d, y1 - d


def _mask(shape, boxes) -> torch.Tensor:
    m = torch.zeros(shape, dtype=torch.bool)
    for x0, y0, x1, y1 in boxes:
        m[y0:y1, x0:x1] = True
    return m


@pytest.fixture(scope="module")
def det():
    torch.set_num_threads(1)
    return load_estimator(DET_CARD)


@pytest.fixture(scope="module")
def cls():
    torch.set_num_threads(1)
    return load_estimator(CLS_CARD)


def test_cards_load_from_the_installed_package_with_parity(det, cls):
    package = Path(importlib.util.find_spec("rapidocr").submodule_search_locations[0]).resolve()
    for est, repair in ((det, "auto_pad"), (cls, "Constant node")):
        assert est.card.path.is_relative_to(package)
        assert est.parity <= est.card.parity_tol
        assert any(repair in r for r in est.repairs), est.repairs
        assert any("tapped the logits" in r for r in est.repairs), est.repairs
    assert det.task == "segmentation" and cls.task == "classification"


def test_detector_finds_dark_text_on_light_paper_at_a_non_square_size(det):
    x, boxes = _page(320, 240)  # not multiples of 32 in H: the adapter feeds 256x320 and resizes the map back
    with torch.no_grad():
        prob = det(x)[0]
        blank = det(torch.tensor(PAPER, dtype=torch.float32).view(1, 3, 1, 1).expand(1, 3, 240, 320) / 255)[0]
    assert prob.shape == (240, 320) and blank.shape == (240, 320)
    kernels = [_db_kernel(b) for b in boxes]
    for k in kernels:
        assert float(prob[k[1]:k[3], k[0]:k[2]].mean()) > 0.5, k
    for b in boxes:  # the whole ink box is mostly above rapidocr's binarisation threshold 0.3
        assert float((prob[b[1]:b[3], b[0]:b[2]] > 0.3).float().mean()) > 0.4, b
    assert float(prob[~_mask(prob.shape, boxes)].mean()) < 0.05
    assert float(blank.mean()) < 0.05


def test_rapidocr_postprocess_on_the_map_boxes_every_line(det):
    """The probability map is the one rapidocr binarises: its own DB post-process finds one box per line."""
    from rapidocr.ch_ppocr_det.utils import DBPostProcess

    x, boxes = _page(320, 240)
    with torch.no_grad():
        prob = det(x).numpy()
    post = DBPostProcess(thresh=0.3, box_thresh=0.5, unclip_ratio=1.6, use_dilation=True, score_mode="fast")
    found, _ = post(prob[:, None], (240, 320))
    assert len(found) == len(boxes)
    for x0, y0, x1, y1 in boxes:
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        assert any(q[:, 0].min() <= cx <= q[:, 0].max() and q[:, 1].min() <= cy <= q[:, 1].max() for q in found)


def test_gradient_of_text_log_probability_reaches_the_image(det):
    x, boxes = _page(320, 240)
    blank = torch.tensor(PAPER, dtype=torch.float32).view(1, 3, 1, 1).expand(1, 3, 240, 320) / 255
    region = _mask((240, 320), boxes)
    for img in (x, blank):  # found text (p ~ 1) and no text yet (p ~ 0: the co-design starting point)
        img = img.clone().requires_grad_(True)
        det.predict(img).logp[0][region].mean().backward()
        g = img.grad
        assert torch.isfinite(g).all()
        assert float(g.abs().max()) > 0


def _crop(text: str, width: int = 192, height: int = 48) -> torch.Tensor:
    im = Image.new("RGB", (width, height), (240, 240, 240))
    draw, font = ImageDraw.Draw(im), _font(32)
    x0, y0, x1, y1 = draw.textbbox((0, 0), text, font=font)
    draw.text(((width - (x1 - x0)) // 2 - x0, (height - (y1 - y0)) // 2 - y0), text, fill=(10, 10, 10), font=font)
    return _to_tensor(im)


def test_classifier_tells_upright_from_upside_down_text(cls):
    crops = torch.cat([_crop("Hello world"), _crop("CODESIGN"), _crop("text 123")])  # rapidocr's 192x48 crops
    with torch.no_grad():
        p_up = cls(crops)
        p_down = cls(torch.flip(crops, dims=(2, 3)))  # the same crops rotated 180 degrees
        p_other = cls(torch.cat([c := _crop("abc 42", 240, 60), torch.flip(c, dims=(2, 3))]))  # resized by the adapter
    assert p_up.shape == (3, 2)
    assert (p_up.argmax(1) == 0).all(), p_up
    assert (p_down.argmax(1) == 1).all(), p_down
    assert p_other.argmax(1).tolist() == [0, 1], p_other
