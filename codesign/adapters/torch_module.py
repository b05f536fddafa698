"""Torch estimators: an ``nn.Module`` from a factory + state dict, a TorchScript file, or a Python entry point.

* ``kind = "torch"``: ``factory = "module:function"`` builds the architecture (called with no arguments), and
  ``path`` (optional) is a state-dict file, read with ``torch.load(..., weights_only=True)`` only.
* ``kind = "torchscript"``: ``path`` is a ``torch.jit.save`` file.
* ``kind = "python"``: ``entry = "module:factory"``; the factory is called as ``factory(card)`` and returns an
  ``nn.Module`` (or any callable tensor → outputs). ``path``, when given, is the factory's to read.

``module`` is first looked up as a ``module.py`` file (or dotted path of folders) next to the card, then as an
importable module. The network runs in its own dtype: images of another float dtype are cast on the way in
(differentiably) and outputs cast back.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path
from typing import Any, Callable

import torch
from torch import Tensor, nn

from codesign.adapters.base import Estimator, freeze
from codesign.adapters.card import EstimatorCard
from codesign.errors import InputError

__all__ = ["TorchEstimator", "resolve_entry", "load_torch_estimator"]


def resolve_entry(spec: str, card: EstimatorCard, key: str) -> Callable[..., Any]:
    """``"module:attr"`` → the attribute; ``module`` is a file next to the card or an importable module."""
    mod_name, _, attr = spec.partition(":")
    rel = Path(*mod_name.split(".")).with_suffix(".py")
    local = card.source.parent / rel
    try:
        if local.is_file():
            # Keyed by path and content: a file edited next to the card (say, in a notebook session) is reloaded.
            digest = hashlib.sha1(str(local.resolve()).encode() + b"\0" + local.read_bytes()).hexdigest()[:16]
            unique = f"_codesign_card_{digest}_{rel.stem}"
            module = sys.modules.get(unique)
            if module is None:
                loader_spec = importlib.util.spec_from_file_location(unique, local)
                assert loader_spec is not None and loader_spec.loader is not None
                module = importlib.util.module_from_spec(loader_spec)
                sys.modules[unique] = module
                loader_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(mod_name)
    except ImportError as e:
        raise InputError(f"estimator card {card.label}: estimator.{key} = {spec!r}: cannot import {mod_name!r} ({e})") from None
    fn = getattr(module, attr, None)
    if fn is None or not callable(fn):
        raise InputError(f"estimator card {card.label}: estimator.{key} = {spec!r}: {mod_name} has no callable {attr!r}")
    return fn


def _float_dtype(module: Any) -> torch.dtype | None:
    if isinstance(module, nn.Module):
        for t in list(module.parameters()) + list(module.buffers()):
            if t.is_floating_point():
                return t.dtype
    return None


class TorchEstimator(Estimator):
    """A frozen torch network (module or callable) behind a card."""

    def __init__(self, card: EstimatorCard, net: Callable[[Tensor], Any]):
        super().__init__(card)
        if isinstance(net, nn.Module):
            freeze(net)
        self.net = net
        self._freeze_all()

    def run_network(self, x: Tensor) -> Any:
        dtype = _float_dtype(self.net)
        if dtype is None or dtype == x.dtype:
            return self.net(x)
        out = self.net(x.to(dtype))
        return _cast(out, x.dtype)


def _cast(out: Any, dtype: torch.dtype) -> Any:
    if isinstance(out, Tensor):
        return out.to(dtype) if out.is_floating_point() else out
    if isinstance(out, dict):
        return type(out)((k, _cast(v, dtype)) for k, v in out.items())
    if isinstance(out, (tuple, list)):
        return type(out)(_cast(v, dtype) for v in out)
    return out


def load_torch_estimator(card: EstimatorCard) -> TorchEstimator:
    """Build the estimator for a ``torch`` / ``torchscript`` / ``python`` card."""
    if card.kind == "torch":
        assert card.factory is not None
        net = resolve_entry(card.factory, card, "factory")()
        if not isinstance(net, nn.Module):
            raise InputError(f"estimator card {card.label}: estimator.factory returned {type(net).__name__}, not an nn.Module")
        if card.path is not None:
            try:
                state = torch.load(card.path, map_location="cpu", weights_only=True)
            except Exception as e:  # unpickling errors come in many types; report them on one line
                msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise InputError(f"estimator card {card.label}: estimator.path = {card.path.name}: not a weights-only state dict ({msg})") from None
            if not isinstance(state, dict):
                raise InputError(f"estimator card {card.label}: estimator.path = {card.path.name}: expected a state dict")
            try:
                net.load_state_dict(state)
            except RuntimeError as e:
                msg = str(e).strip().splitlines()[0]
                raise InputError(f"estimator card {card.label}: estimator.path does not match the factory's module: {msg}") from None
        return TorchEstimator(card, net)
    if card.kind == "torchscript":
        assert card.path is not None
        try:
            net = torch.jit.load(str(card.path), map_location="cpu")
        except RuntimeError as e:
            msg = str(e).strip().splitlines()[0]
            raise InputError(f"estimator card {card.label}: estimator.path = {card.path.name}: not a TorchScript file ({msg})") from None
        return TorchEstimator(card, net)
    if card.kind == "python":
        assert card.entry is not None
        net = resolve_entry(card.entry, card, "entry")(card)
        if not callable(net):
            raise InputError(f"estimator card {card.label}: estimator.entry returned {type(net).__name__}, not callable")
        return TorchEstimator(card, net)
    raise InputError(f"estimator card {card.label}: kind {card.kind!r} is not a torch kind")
