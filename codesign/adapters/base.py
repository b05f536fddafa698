"""The one estimator contract every frozen task model is seen through.

An :class:`Estimator` takes float images (B, 3, H, W), sRGB in [0, 1], at any size, and returns the task
output:

* segmentation: (B, H, W) per-pixel probability of the card's target channel, at the input resolution;
* classification: (B, C) class probabilities (the card's ``channel`` is the target class);
* detection: (B, N) target-class score of each box.

:meth:`Estimator.predict` returns the whole :class:`~codesign.adapters.preprocessing.TaskOutput`: the
probabilities with their logarithms taken from the logits (what task losses use) and, for detectors, the
boxes in xyxy pixels of the given image. :meth:`Estimator.check_contract` runs a probe image once at load and
refuses outputs that contradict the card (a box format they do not follow, a class the model does not have).

The adapter owns resizing, layout, value range, mean/std, channel order, output selection, activation and
channel (:mod:`codesign.adapters.preprocessing`), so the optimiser never knows them. Parameters are frozen
(``requires_grad`` False) and the module stays in eval mode (``train()`` is a no-op); gradients flow to the
input image. Bad inputs and bad network outputs (NaN/inf, wrong rank) raise a one-line ValueError naming the
card and the tensor.

Subclasses implement :meth:`Estimator.run_network`: network-input tensor → raw outputs (tensor, tuple or
name → tensor mapping).

Example:
    >>> est = load_estimator("estimators/tinyseg/card.toml")       # doctest: +SKIP
    >>> prob = est(torch.rand(2, 3, 96, 160))                      # doctest: +SKIP
    >>> prob.shape                                                  # doctest: +SKIP
    torch.Size([2, 96, 160])
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from jaxtyping import Float
from torch import Tensor, nn

from codesign.adapters.card import EstimatorCard
from codesign.adapters.preprocessing import TaskOutput, network_size, postprocess_task, preprocess, select_output
from codesign.errors import InputError

__all__ = ["Estimator", "freeze"]


def freeze(module: nn.Module) -> nn.Module:
    """Put a module in eval mode with every parameter's ``requires_grad`` off; returns it."""
    module.eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return module


class Estimator(nn.Module):
    """A frozen task model behind the card's pre/post-processing (see module docs)."""

    output_names: Sequence[str] = ()

    def __init__(self, card: EstimatorCard):
        super().__init__()
        self.card = card

    @property
    def task(self) -> str:
        return self.card.task

    @property
    def target(self) -> int:
        """Target channel (segmentation) or class (classification)."""
        return self.card.output.channel

    def _freeze_all(self) -> None:
        """Subclasses call this at the end of ``__init__``: eval mode, no parameter gradients."""
        self.requires_grad_(False)
        super().train(False)

    def train(self, mode: bool = True) -> "Estimator":
        """Estimators are frozen: always stays in eval mode."""
        return super().train(False)

    def run_network(self, x: Tensor) -> Any:
        """Network input (preprocessed) → raw outputs. Implemented by each adapter."""
        raise NotImplementedError(f"{type(self).__name__} must implement run_network")

    def check_images(self, images: Any) -> None:
        """Raise a one-line ValueError naming the card when ``images`` is not (B, 3, H, W) floats."""
        label = self.card.label
        if not isinstance(images, Tensor):
            raise ValueError(f"estimator {label}: images must be a torch.Tensor (B, 3, H, W), got {type(images).__name__}")
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(
                f"estimator {label}: images tensor has shape {tuple(images.shape)}, expected (B, 3, H, W) channels-first sRGB"
            )
        if not images.is_floating_point():
            raise ValueError(f"estimator {label}: images tensor has dtype {images.dtype}, expected float in [0, 1]")
        if images.shape[0] == 0 or images.shape[2] < 2 or images.shape[3] < 2:
            raise ValueError(f"estimator {label}: images tensor has shape {tuple(images.shape)}, too small")
        bad = ~torch.isfinite(images.detach())
        if bool(bad.any()):
            raise ValueError(f"estimator {label}: images tensor {tuple(images.shape)} has {int(bad.sum())} NaN/inf value(s)")

    def forward(self, images: Float[Tensor, "b 3 h w"]) -> Tensor:
        """Images (B, 3, H, W) sRGB [0, 1] → (B, H, W) probabilities, (B, C) class probabilities or (B, N) box scores."""
        return self.predict(images).prob

    def network_input(self, images: Float[Tensor, "b 3 h w"]) -> Tensor:
        """Images (B, 3, H, W) sRGB resized (differentiably) to the size the network reads them at.

        ``predict(network_input(x), out_size=(H, W))`` equals ``predict(x)``; in between, per-image colour
        operations (the co-design's photometric jitter) cost the network's pixels, not the frame's.
        """
        from codesign.adapters.preprocessing import resize_images

        if self.crops:  # the crop is taken from the frame itself
            return images
        return resize_images(images, network_size(self.card.input, images.shape[-2], images.shape[-1]))

    @property
    def crops(self) -> bool:
        """Whether the network reads a crop around the object (``[input] crop = "object"``): callers then pass the
        object's boxes to :meth:`predict`."""
        return self.card.input.crop == "object"

    def predict(self, images: Float[Tensor, "b 3 h w"], out_size: tuple[int, int] | None = None,
                boxes: Tensor | None = None) -> TaskOutput:
        """Images (B, 3, H, W) sRGB [0, 1] → the task's :class:`TaskOutput` (probabilities, log-probabilities, boxes).

        ``out_size`` (H, W): the frame the images were resized from (:meth:`network_input`); outputs are given in
        its pixels (segmentation maps at that size, boxes in its coordinates). Default: the images' own size.
        ``boxes`` (B, 4) xyxy pixels: the object in each image, needed when the card crops around it
        (:attr:`crops`); outputs are then mapped back to the whole image.
        """
        if self.crops:
            if boxes is None:
                raise ValueError(f"estimator {self.card.label}: input.crop = 'object' reads a crop around the object; "
                                 "pass the object's boxes (predict(images, boxes=...))")
            from codesign.adapters.crop import predict_on_crops

            self.check_images(images)
            return predict_on_crops(self, images, boxes)
        return self._predict(images, out_size)

    def _predict(self, images: Tensor, out_size: tuple[int, int] | None = None) -> TaskOutput:
        self.check_images(images)
        b, _, h, w = images.shape
        if out_size is not None:
            h, w = int(out_size[0]), int(out_size[1])
        x = preprocess(images, self.card.input)
        try:
            outputs = self.run_network(x)
        except (RuntimeError, ValueError, IndexError) as e:
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ValueError(
                f"estimator {self.card.label}: the network rejected its input tensor of shape {tuple(x.shape)} "
                f"(check [input] size/layout in the card): {msg}"
            ) from e
        raw = select_output(outputs, self.card.output, self.card, self.output_names)
        return postprocess_task(raw, self.card, h, w, b)

    @torch.no_grad()
    def check_contract(self, seed: int = 0) -> None:
        """Run one seeded probe image through the model; raise a one-line InputError naming the card where the
        outputs contradict it (rank, classes, channels, and for detectors a box format no box follows)."""
        spec = self.card.input
        h, w = network_size(spec, 128, 128) if spec.size is None else (spec.size[1], spec.size[0])
        g = torch.Generator().manual_seed(seed)
        try:
            out = self._predict(torch.rand(1, 3, h, w, generator=g))
        except InputError:
            raise
        except ValueError as e:
            # A plain image of the card's own input size: what fails here (the network refusing it, outputs of
            # the wrong rank, NaN, classes the card names but the model lacks) is the card's or the model's fault.
            raise InputError(str(e)) from e
        if out.boxes is not None and out.boxes.shape[1] > 0:
            bx = out.boxes
            det = self.card.output.detection
            fmt = det.box_format if det is not None else "xyxy"
            if bool((bx[..., 2] < bx[..., 0]).all()) or bool((bx[..., 3] < bx[..., 1]).all()):
                what = "x2 < x1 or y2 < y1" if fmt == "xyxy" else "negative widths or heights"
                raise InputError(f"estimator card {self.card.label}: every box of the probe image has {what}: the outputs "
                                 f"contradict output.box_format = {fmt!r}; set the format the model writes")

    def extra_repr(self) -> str:
        return f"card={self.card.label}, task={self.card.task}, kind={self.card.kind}"

