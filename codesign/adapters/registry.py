"""One entry point from an estimator card to a frozen :class:`~codesign.adapters.base.Estimator`.

Example:
    >>> est = load_estimator("estimators/tinyseg_miss/card.toml")    # doctest: +SKIP
    >>> est.parity < 1e-3, est.task                                   # doctest: +SKIP
    (True, 'segmentation')
"""

from __future__ import annotations

from pathlib import Path

from typing_extensions import assert_never

from codesign.adapters.base import Estimator
from codesign.adapters.card import EstimatorCard, load_card

__all__ = ["load_estimator", "estimator_from_card"]


def estimator_from_card(card: EstimatorCard, *, force: bool = False) -> Estimator:
    """Build the estimator a parsed card describes (``force`` accepts an ONNX conversion above parity_tol) and
    check its outputs against the card on a probe image (:meth:`Estimator.check_contract`)."""
    est = _build(card, force)
    est.check_contract()
    return est


def _build(card: EstimatorCard, force: bool) -> Estimator:
    if card.kind == "onnx":
        if card.gradient in ("spsa", "nes"):
            from codesign.adapters.blackbox import load_blackbox_estimator

            return load_blackbox_estimator(card)
        from codesign.adapters.onnx import load_onnx_estimator

        return load_onnx_estimator(card, force=force)
    if card.kind in ("torch", "torchscript", "python"):
        from codesign.adapters.torch_module import load_torch_estimator

        return load_torch_estimator(card)
    assert_never(card.kind)


def load_estimator(card_path: str | Path, *, force: bool = False) -> Estimator:
    """Read the card at ``card_path`` and load its model, frozen and in eval mode."""
    return estimator_from_card(load_card(card_path), force=force)
