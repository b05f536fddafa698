"""Tests for optim/constraints.py: each budget term's value, zero point, gradients and bad inputs."""

from __future__ import annotations

import math

import pytest
import torch

from codesign.colour import delta_e2000_rgb
from codesign.fields.perturbation import PerturbationField, PerturbationGrid, apply_delta
from codesign.optim.constraints import (
    Budget,
    BudgetInputs,
    DeltaE2000Budget,
    LinfBound,
    PalettePenalty,
    PerturbationNorm,
    PrintGamutPenalty,
    TotalVariation,
    masked_mean,
)
from tests._fields_standin import AABB


def test_norm_matches_definition_and_safe_at_zero():
    delta = torch.tensor([[3.0, 0.0, 0.0], [0.0, 4.0, 0.0]])
    assert PerturbationNorm(weight=2.0)(BudgetInputs(delta=delta)).item() == pytest.approx(10.0)
    rms = PerturbationNorm(weight=1.0, reduce="rms").value(delta, torch.tensor([1.0, 3.0]))
    assert rms.item() == pytest.approx(math.sqrt((9 + 3 * 16) / 4))
    z = torch.zeros(5, 3, requires_grad=True)
    v = PerturbationNorm().value(z)
    v.backward()
    assert v.item() == 0.0 and torch.isfinite(z.grad).all()


def test_linf_hinge_and_projection():
    before = torch.full((4, 4, 3), 0.5)
    after = before.clone()
    after[0, 0, 0] = 0.9
    lb = LinfBound(eps=0.1)
    assert lb.value(before, before).item() == 0.0
    assert lb.value(before, after).item() == pytest.approx(0.3**2 / 16, rel=1e-4)
    proj = lb.project(before, after)
    assert (proj - before).abs().max().item() == pytest.approx(0.1, abs=1e-6)
    with pytest.raises(ValueError, match="eps"):
        LinfBound(eps=2.0)


def test_field_max_change_bounds_effective_change_for_huge_delta():
    pert = PerturbationField(AABB, grid=PerturbationGrid(decoder="linear", base_resolution=4, levels=2),
                             max_change=0.05)
    with torch.no_grad():
        for g in pert.grids:
            g.fill_(1e6)
    x = torch.rand(100, 3) * 0.4 - 0.2
    rgb = torch.rand(100, 3)
    change = apply_delta(rgb, pert.delta_rgb(x)) - rgb
    assert torch.isfinite(change).all() and change.abs().max() <= 0.05 + 1e-6


def test_delta_e_budget_matches_colour_module_and_hinge():
    g = torch.Generator().manual_seed(0)
    before = torch.rand(6, 5, 3, generator=g)
    after = (before + 0.05).clamp(0, 1)
    mask = torch.zeros(6, 5)
    mask[2:4] = 1
    m = DeltaE2000Budget.mean_delta_e(before, after, mask)
    torch.testing.assert_close(m, delta_e2000_rgb(before, after)[2:4].mean())
    assert DeltaE2000Budget(max_mean=100.0).value(before, after, mask).item() == 0.0
    assert DeltaE2000Budget(max_mean=0.0).value(before, after, mask).item() == pytest.approx(m.item() ** 2, rel=1e-5)
    a = before.clone().requires_grad_(True)
    DeltaE2000Budget()(BudgetInputs(before=before, after=a, mask=mask)).backward()
    assert torch.isfinite(a.grad).all()


def test_nan_estimator_input_raises_clear_error():
    before = torch.rand(4, 4, 3)
    after = before.clone()
    after[1, 1, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        DeltaE2000Budget()(BudgetInputs(before=before, after=after))
    with pytest.raises(ValueError, match="NaN"):
        PerturbationNorm()(BudgetInputs(delta=torch.full((2, 3), float("inf"))))


def test_total_variation_image_and_grid():
    change = torch.zeros(5, 5, 3)
    assert TotalVariation.image_tv(change).item() == 0.0
    change[:, 2:] = 1.0  # one vertical edge of height 1 in 3 channels
    tv = TotalVariation.image_tv(change)
    assert tv.item() == pytest.approx(5 * 3.0 / 20, rel=1e-5)  # du: 5 of the 20 differences are 3; dv: 0
    pert = PerturbationField(AABB, grid=PerturbationGrid(decoder="linear", base_resolution=4, levels=1))
    inp = BudgetInputs(perturbation=pert)
    assert TotalVariation(on="grid")(inp).item() == 0.0
    with torch.no_grad():
        pert.grids[0][..., 0] = 1.0
    assert TotalVariation(on="grid")(inp).item() > 0
    with pytest.raises(ValueError, match="grid_tv"):
        TotalVariation(on="grid")(BudgetInputs())


def test_palette_penalty_zero_on_palette_and_positive_off():
    pal = torch.tensor([[1.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    before = torch.full((2, 2, 3), 0.5)
    on = pal[torch.tensor([[0, 1], [1, 0]])]
    pp = PalettePenalty(pal)
    assert pp.value(before, on).item() == pytest.approx(0.0, abs=1e-3)
    off = torch.full((2, 2, 3), 0.2)
    assert pp.value(before, off).item() > 10.0
    assert PalettePenalty(pal, metric="de2000").value(before, off).item() > 5.0
    assert pp.value(before, before).item() == 0.0  # unchanged pixels do not count
    with pytest.raises(ValueError, match="palette"):
        PalettePenalty(torch.zeros(3))


def test_print_gamut_penalty():
    grey = torch.full((2, 2, 3), 0.5)
    assert PrintGamutPenalty().value(grey).item() == 0.0
    assert PrintGamutPenalty().value(torch.zeros(2, 2, 3)).item() > 0  # black: L = 0 < 5
    assert PrintGamutPenalty(max_chroma=20.0).value(torch.tensor([[[1.0, 0.0, 0.0]]])).item() > 0


def test_budget_composition_and_masked_mean():
    before = torch.rand(4, 4, 3)
    budget = Budget(norm=PerturbationNorm(weight=1.0), de=DeltaE2000Budget(weight=1.0), tv=TotalVariation())
    terms = budget(BudgetInputs(delta=torch.zeros(3, 3), before=before))
    assert set(terms) == {"norm", "de", "tv", "total"} and terms["total"].item() == 0.0
    after = (before + 0.1).clamp(0, 1)
    terms = budget(BudgetInputs(delta=torch.ones(3, 3), before=before, after=after))
    total = terms["norm"] + terms["de"] + terms["tv"]
    torch.testing.assert_close(terms["total"], total)
    with pytest.raises(ValueError, match="needs BudgetInputs.delta"):
        budget(BudgetInputs(before=before))
    with pytest.raises(ValueError, match="reserved"):
        Budget(total=PerturbationNorm())
    assert masked_mean(torch.ones(3, 3), torch.zeros(3, 3)).item() == 0.0
