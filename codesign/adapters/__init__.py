"""Frozen task estimators behind one contract (see :mod:`codesign.adapters.base`)."""

from codesign.adapters.base import Estimator
from codesign.adapters.card import EstimatorCard, load_card
from codesign.adapters.registry import estimator_from_card, load_estimator

__all__ = ["Estimator", "EstimatorCard", "load_card", "load_estimator", "estimator_from_card"]
