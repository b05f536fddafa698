"""Sampling: AABB clipping (misses, camera inside), stratified bins, inverse-CDF importance sampling."""

from __future__ import annotations

import torch

from codesign.render.sampling import bin_midpoints, merge_bins, sample_pdf, stratified_bins
from codesign.render.volrend import composite

AABB = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def test_bins_are_clipped_to_box_and_near_far(dtype):
    o = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, 3.0]], dtype=dtype)
    d = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]], dtype=dtype)
    t, hit = stratified_bins(o, d, near=torch.tensor([0.0, 2.5], dtype=dtype), far=3.5, n_samples=8, aabb=AABB)
    assert hit.all()
    assert float(t[0, 0]) == 2.0 and float(t[0, -1]) == 3.5  # box entry, then far
    assert float(t[1, 0]) == 2.5 and float(t[1, -1]) == 3.5  # near beats box entry
    assert (t[:, 1:] >= t[:, :-1]).all()


def test_perturbed_bins_tile_the_segment_and_are_seeded():
    o = torch.zeros(50, 3) + torch.tensor([0.0, 0.0, 4.0])
    d = torch.nn.functional.normalize(torch.tensor([0.0, 0.0, -1.0]) + 0.1 * torch.randn(50, 3), dim=-1)
    a, hit = stratified_bins(o, d, near=0.0, far=10.0, n_samples=16, aabb=AABB, perturb=True,
                             generator=torch.Generator().manual_seed(1))
    b, _ = stratified_bins(o, d, near=0.0, far=10.0, n_samples=16, aabb=AABB, perturb=True,
                           generator=torch.Generator().manual_seed(1))
    det, _ = stratified_bins(o, d, near=0.0, far=10.0, n_samples=16, aabb=AABB)
    assert torch.equal(a, b) and not torch.equal(a, det)
    assert torch.equal(a[:, 0], det[:, 0]) and torch.allclose(a[:, -1], det[:, -1])
    assert (a[:, 1:] > a[:, :-1])[hit].all()


def test_rays_missing_the_box_show_only_background():
    o = torch.tensor([[5.0, 5.0, 5.0], [0.0, 3.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # away from / parallel past the box
    t, hit = stratified_bins(o, d, near=0.0, far=100.0, n_samples=8, aabb=AABB)
    assert not hit.any()
    assert torch.equal(t[:, 1:] - t[:, :-1], torch.zeros(2, 8))
    out = composite(torch.full((2, 8), 1e6), torch.rand(2, 8, 3), t, background=torch.tensor([0.1, 0.2, 0.3]))
    assert torch.equal(out["opacity"], torch.zeros(2))
    assert torch.equal(out["rgb"], torch.tensor([0.1, 0.2, 0.3]).expand(2, 3))


def test_camera_inside_the_box_samples_from_near_to_exit():
    o = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    t, hit = stratified_bins(o, d, near=0.0, far=100.0, n_samples=4, aabb=AABB)
    assert hit.all()
    torch.testing.assert_close(t[:, 0], torch.zeros(2))
    torch.testing.assert_close(t[:, -1], torch.tensor([1.0, 1.5]))
    t2, _ = stratified_bins(o, d, near=0.25, far=100.0, n_samples=4, aabb=AABB)
    torch.testing.assert_close(t2[:, 0], torch.full((2,), 0.25))


def test_sample_pdf_all_zero_weights_falls_back_to_uniform():
    bins = torch.linspace(2.0, 4.0, 9).expand(3, 9).contiguous()
    w = torch.zeros(3, 8)
    s = sample_pdf(bins, w, 1000, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(s).all()
    assert (s >= 2.0).all() and (s <= 4.0).all()
    hist = torch.histc(s[0], bins=8, min=2.0, max=4.0) / 1000
    assert (hist - 1 / 8).abs().max() < 0.05
    det = sample_pdf(bins, w, 7, deterministic=True)
    torch.testing.assert_close(det[0], torch.linspace(2.0, 4.0, 9)[1:-1])


def test_sample_pdf_concentrates_where_the_weight_is_and_follows_the_pdf():
    bins = torch.linspace(0.0, 1.0, 5).expand(2, 5).contiguous()
    w = torch.tensor([[0.0, 0.0, 1.0, 0.0], [0.1, 0.2, 0.3, 0.4]])
    s = sample_pdf(bins, w, 4000, generator=torch.Generator().manual_seed(0))
    assert (s[0] >= 0.5).all() and (s[0] <= 0.75).all()
    hist = torch.histc(s[1], bins=4, min=0.0, max=1.0) / 4000
    assert (hist - w[1]).abs().max() < 0.03
    assert (s[:, 1:] >= s[:, :-1]).all()


def test_sample_pdf_mixed_zero_and_nonzero_rows_and_degenerate_bins():
    bins = torch.stack([torch.linspace(0, 1, 5), torch.full((5,), 3.0)])  # second: a missed ray's bins
    w = torch.tensor([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    s = sample_pdf(bins, w, 16, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(s).all()
    assert (s[1] == 3.0).all()
    assert (s[0] >= 0.25).all() and (s[0] <= 0.5).all()


def test_merge_bins_tiles_segment_around_all_samples():
    bins = torch.linspace(1.0, 2.0, 5)[None]
    extra = torch.tensor([[1.3, 1.31, 1.9]])
    m = merge_bins(bins, extra)
    assert m.shape == (1, 8)
    assert float(m[0, 0]) == 1.0 and float(m[0, -1]) == 2.0
    assert (m[:, 1:] >= m[:, :-1]).all()
    pts = torch.sort(torch.cat([bin_midpoints(bins), extra], -1)).values
    assert ((pts >= m[:, :-1]) & (pts <= m[:, 1:])).all()  # every sample lies inside its bin
