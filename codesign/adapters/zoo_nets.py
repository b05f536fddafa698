"""Architectures of the bundled toy estimators (``estimators/``): tiny U-Nets for binary segmentation and a
tiny one-class box detector.

``TinyUNet`` runs its first level at full resolution; ``TinySegNet`` (the zoo's nets, via :func:`tinyseg`)
starts with a stride-2 convolution and predicts at half resolution, upsampling the logits bilinearly to the
input size: about 3x cheaper to train on a CPU for the same width, with a dilated bottleneck for context.

Used by ``estimators/make_zoo.py`` to train and export the zoo, and by the zoo's torch cards
(``factory = "codesign.adapters.zoo_nets:tinyseg"``) to rebuild the module for a state dict.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["TinySegNet", "TinyUNet", "TinyDetNet", "tinyseg", "tinydet", "tinydet_probs"]


def _block(cin: int, cout: int, dilation: int = 1, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=dilation, dilation=dilation, bias=False), nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class TinyUNet(nn.Module):
    """Three-level U-Net: images (B, 3, H, W) in [0, 1] (H, W multiples of 4) → logits (B, 1, H, W).

    Blocks are conv-BN-ReLU twice (BatchNorm uses its running statistics in eval mode, as exported).
    Decoder upsampling is bilinear (``align_corners=False``), which exports to an opset-17 ``Resize``.
    """

    def __init__(self, width: int = 16):
        super().__init__()
        c = int(width)
        self.enc1 = _block(3, c)
        self.enc2 = _block(c, 2 * c)
        self.mid = _block(2 * c, 2 * c)
        self.pool = nn.MaxPool2d(2)
        self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)
        self.dec2 = _block(4 * c, 2 * c)
        self.dec1 = _block(3 * c, c)
        self.head = nn.Conv2d(c, 1, 1)

    def forward(self, x: Float[Tensor, "b 3 h w"]) -> Float[Tensor, "b 1 h w"]:
        e1 = self.enc1(x)
        e2 = self.enc2(self.pool(e1))
        m = self.mid(self.pool(e2))
        d2 = self.dec2(torch.cat([self.up(m), e2], 1))
        d1 = self.dec1(torch.cat([self.up(d2), e1], 1))
        return self.head(d1)


class TinySegNet(nn.Module):
    """Half-resolution U-Net: images (B, 3, H, W) in [0, 1] (H, W multiples of 8) → logits (B, 1, H, W).

    A stride-2 conv-BN-ReLU block (H/2), two max-pooled blocks (H/4, and H/8 with a dilation-2 conv for a
    wider view), a decoder with skip connections back to H/2, a 1x1 head and a bilinear upsampling of the
    logits to the input size (``align_corners=False``; exports to opset-17 ``Resize``).
    """

    def __init__(self, width: int = 12):
        super().__init__()
        c = int(width)
        self.enc1 = _block(3, c, stride=2)
        self.enc2 = _block(c, 2 * c)
        self.mid = _block(2 * c, 2 * c, dilation=2)
        self.pool = nn.MaxPool2d(2)
        self.dec2 = _block(4 * c, 2 * c)
        self.dec1 = _block(3 * c, c)
        self.head = nn.Conv2d(c, 1, 1)

    @staticmethod
    def _up(x: Tensor, like: Tensor) -> Tensor:
        return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)

    def forward(self, x: Float[Tensor, "b 3 h w"]) -> Float[Tensor, "b 1 h w"]:
        e1 = self.enc1(x)
        e2 = self.enc2(self.pool(e1))
        m = self.mid(self.pool(e2))
        d2 = self.dec2(torch.cat([self._up(m, e2), e2], 1))
        d1 = self.dec1(torch.cat([self._up(d2, e1), e1], 1))
        return self._up(self.head(d1), x)


def tinyseg() -> TinySegNet:
    """Factory of the zoo's segmentation nets (the cards' ``factory``): an untrained TinySegNet(width=12)."""
    return TinySegNet(width=12)


class TinyDetNet(nn.Module):
    """Anchor-free one-class detector (FCOS-style) with a segmentation branch: images (B, 3, 128, 128) in [0, 1]
    → decoded boxes.

    A :class:`TinySegNet` (``seg``) gives both features (its encoder, stride 8) and a per-pixel "can" logit map;
    the detection head reads the encoder's features with the map's average and maximum over each 8x8 cell, and
    predicts, on a 16x16 grid of cells (stride 8), an objectness logit and the cell centre's distances to the
    box's left, top, right and bottom edges (``softplus × 16`` px). The boxes are decoded in the module, so the
    exported graph outputs what a detector's card reads:

    * ``boxes`` (B, 256, 4): xyxy in pixels of the 128x128 input;
    * ``scores`` (B, 256, 1): objectness logits, or probabilities with ``probabilities=True`` (the ONNX export:
      the graph then ends in its own Sigmoid, as many exported detectors do, and its card sets ``tap = true``).

    No NMS: the co-design loss and the success criterion read every box.
    """

    size = 128
    stride = 8

    def __init__(self, width: int = 12, probabilities: bool = False):
        super().__init__()
        c = int(width)
        self.seg = TinySegNet(width=c)
        self.neck = _block(2 * c + 2, 2 * c)
        self.head = nn.Conv2d(2 * c, 5, 3, padding=1)
        self.probabilities = probabilities
        n = self.size // self.stride
        ys, xs = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
        centres = (torch.stack([xs, ys], -1).reshape(-1, 2).float() + 0.5) * self.stride
        self.register_buffer("centres", centres, persistent=False)

    def forward(self, x: Float[Tensor, "b 3 h w"]) -> tuple[Tensor, Tensor]:
        s = self.seg
        e1 = s.enc1(x)
        e2 = s.enc2(s.pool(e1))
        m = s.mid(s.pool(e2))  # stride 8
        d2 = s.dec2(torch.cat([s._up(m, e2), e2], 1))
        d1 = s.dec1(torch.cat([s._up(d2, e1), e1], 1))
        seg = s._up(s.head(d1), x)  # (B, 1, H, W) logits
        cells = torch.cat([m, F.avg_pool2d(seg, self.stride), F.max_pool2d(seg, self.stride)], 1)
        out = self.head(self.neck(cells)).flatten(2).transpose(1, 2)  # (B, cells, 5)
        logit = out[..., :1]
        dist = F.softplus(out[..., 1:]) * 16.0
        c = self.centres
        boxes = torch.cat([c - dist[..., :2], c + dist[..., 2:]], -1)
        return boxes, (torch.sigmoid(logit) if self.probabilities else logit)


def tinydet() -> TinyDetNet:
    """Factory of the zoo's detector for its torch card: an untrained TinyDetNet(width=12) returning logits."""
    return TinyDetNet(width=12)


def tinydet_probs() -> TinyDetNet:
    """The same detector with its own Sigmoid on the scores (what the ONNX export holds)."""
    return TinyDetNet(width=12, probabilities=True)
