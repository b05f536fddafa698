"""The suite checks codesign's annotations at run time: a wrong shape, dtype or value fails its annotation.

pyproject's pytest ``addopts`` installs jaxtyping's import hook with beartype (``--jaxtyping-packages``) before
any conftest runs, so every ``codesign`` module is imported instrumented. These tests fail if that hook is off
(the calls below would then reach the functions' own checks, or none).
"""

from __future__ import annotations

import sys

import pytest
import torch
from jaxtyping import TypeCheckError

from codesign.objectives import task_loss
from codesign.render.sampling import bin_midpoints, sample_pdf, stratified_bins
from codesign.render.volrend import composite
from tests._unchecked import unchecked


def test_every_codesign_module_is_imported_through_the_hook():
    mods = {name: m for name, m in sys.modules.items() if name == "codesign" or name.startswith("codesign.")}
    assert len(mods) > 10
    plain = sorted(name for name, m in mods.items()
                   if m.__spec__ is not None and m.__spec__.origin and m.__spec__.origin.endswith(".py")
                   and type(m.__spec__.loader).__module__ != "jaxtyping._import_hook")
    assert plain == [], f"imported without the type-check hook: {plain}"


def test_a_wrong_shape_fails_its_annotation():
    sigma, t = torch.rand(2, 4), torch.linspace(0.0, 1.0, 5).expand(2, 5)
    with pytest.raises(TypeCheckError, match="rgb"):
        composite(sigma, torch.rand(2, 4), t)  # rgb (R, S) instead of (R, S, 3)
    with pytest.raises(TypeCheckError, match="rgb"):
        composite(sigma, torch.rand(2, 5, 3), t)  # S = 5 where sigma bound S = 4
    assert composite(sigma, torch.rand(2, 4, 3), t)["rgb"].shape == (2, 3)
    # Off, the same call reaches the function's own check (what a caller outside the suite sees).
    with unchecked(), pytest.raises(ValueError, match="rgb must be"):
        composite(sigma, torch.rand(2, 4), t)


def test_symbolic_sizes_are_checked_between_arguments_and_the_return():
    bins = torch.linspace(0.0, 1.0, 6).expand(3, 6).contiguous()
    assert bin_midpoints(bins).shape == (3, 5)
    assert sample_pdf(bins, torch.rand(3, 5), 7, deterministic=True).shape == (3, 7)
    with pytest.raises(TypeCheckError, match="weights"):
        sample_pdf(bins, torch.rand(3, 6), 7)  # weights need E-1 = 5 columns for 6 edges
    o, d = torch.zeros(4, 3), torch.tensor([[0.0, 0.0, 1.0]]).expand(4, 3)
    t, hit = stratified_bins(o, d, near=0.0, far=1.0, n_samples=8)
    assert t.shape == (4, 9) and hit.shape == (4,)


def test_a_wrong_dtype_and_a_wrong_value_fail_their_annotations():
    d = torch.tensor([[0.0, 0.0, 1.0]]).expand(4, 3)
    with pytest.raises(TypeCheckError, match="origins"):
        stratified_bins(torch.zeros(4, 3, dtype=torch.int64), d, near=0.0, far=1.0, n_samples=8)  # ints, not floats
    assert stratified_bins(torch.zeros(4, 3, dtype=torch.float64), d.double(), near=0, far=1, n_samples=8)[0].dtype \
        == torch.float64  # any float dtype; an int where a float is annotated (near=0) is a float (PEP 484)
    with pytest.raises(TypeCheckError, match="kind"):
        task_loss("hinge", torch.rand(1, 4, 4), torch.ones(1, 4, 4))  # type: ignore[arg-type]
