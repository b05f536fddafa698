"""Tests for optim/eot.py: determinism, jitter sizes, held-out refusal, differentiable photometric jitter."""

from __future__ import annotations

import math

import pytest
import torch

from codesign.data.types import FrameSet
from codesign.geometry.lie import so3_log
from codesign.optim.eot import EOTSampler, Photometric, check_finite_image, photometric_jitter
from tests._fields_standin import make_frame


def _frames(n=3):
    return [make_frame(16, 12, seed=i) for i in range(n)]


def test_deterministic_by_seed_and_reset():
    fr = _frames()
    kw = dict(batch=4, pose_jitter_deg=3.0, pose_jitter_m=0.01, brightness=0.1, contrast=0.2, white_balance=0.1,
              noise_std=0.02)
    a = EOTSampler(fr, seed=5, **kw).sample()
    b = EOTSampler(fr, seed=5, **kw).sample()
    c = EOTSampler(fr, seed=6, **kw).sample()
    assert [d.frame_index for d in a] == [d.frame_index for d in b]
    assert all(torch.equal(x.frame.obj2cam, y.frame.obj2cam) and x.photometric == y.photometric for x, y in zip(a, b))
    assert any(not torch.equal(x.frame.obj2cam, y.frame.obj2cam) for x, y in zip(a, c))
    s = EOTSampler(fr, seed=5, **kw)
    first = s.sample()
    s.reset()
    assert [d.photometric for d in s.sample()] == [d.photometric for d in first]
    img = fr[0].background
    assert torch.equal(EOTSampler.photometric(img, a[0]), EOTSampler.photometric(img, b[0]))


def test_pose_jitter_statistics_and_frames_untouched():
    fr = _frames(1)
    orig = fr[0].obj2cam.clone()
    s = EOTSampler(fr, batch=400, pose_jitter_deg=2.0, pose_jitter_m=0.005, seed=0)
    draws = s.sample()
    assert torch.equal(fr[0].obj2cam, orig)
    rel = torch.stack([torch.linalg.inv(orig.double()) @ d.frame.obj2cam.double() for d in draws])
    # Translation of the object origin in the camera frame = jitter t (rotation is about the object origin).
    t = torch.stack([d.frame.obj2cam[:3, 3].double() - orig[:3, 3].double() for d in draws])
    w = so3_log(rel[:, :3, :3])
    assert abs(float(w.std()) - math.radians(2.0)) < 0.15 * math.radians(2.0)
    assert abs(float(t.std()) - 0.005) < 0.15 * 0.005
    for d in draws[:5]:
        torch.testing.assert_close(d.pose_delta.double() @ orig.double(), d.frame.obj2cam.double())


def test_no_jitter_is_identity():
    fr = _frames(2)
    d = EOTSampler(fr, seed=0).sample()[0]
    assert d.frame is fr[d.frame_index]
    img = torch.rand(12, 16, 3)
    assert photometric_jitter(img, d.photometric) is img


def test_heldout_frames_refused():
    fr = _frames(3)
    with pytest.raises(ValueError, match="held-out"):
        EOTSampler(fr, heldout=[fr[1]])
    with pytest.raises(ValueError, match="held-out"):
        EOTSampler(FrameSet(train=fr, heldout=[make_frame(16, 12, seed=2)]))  # same name as fr[2]
    s = EOTSampler(FrameSet(train=fr[:2], heldout=[fr[2]]), batch=50, seed=0)
    assert {d.frame_index for d in s.sample()} == {0, 1}
    with pytest.raises(ValueError, match="at least one"):
        EOTSampler([])


def test_photometric_jitter_differentiable_bounded_and_layouts():
    img = torch.rand(2, 3, 8, 8, requires_grad=True)
    p = Photometric(gains=(1.1, 0.9, 1.0), contrast=1.2, brightness=0.05, noise_std=0.01, noise_seed=3)
    out = photometric_jitter(img, p, channel_dim=1)
    assert out.shape == img.shape and out.min() >= 0 and out.max() <= 1
    out.sum().backward()
    assert torch.isfinite(img.grad).all() and img.grad.abs().sum() > 0
    hwc = photometric_jitter(img.detach().permute(0, 2, 3, 1), p)
    torch.testing.assert_close(hwc, out.detach().permute(0, 2, 3, 1))
    # Contrast/brightness without noise follow the formula clip(c * g * I + b).
    q = Photometric(gains=(1.0, 1.0, 2.0), contrast=0.5, brightness=0.1)
    x = torch.full((1, 1, 3), 0.4)
    torch.testing.assert_close(photometric_jitter(x, q), torch.tensor([[[0.3, 0.3, 0.5]]]))


def test_nan_input_guarded():
    img = torch.rand(4, 4, 3)
    img[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        photometric_jitter(img, Photometric(brightness=0.1))
    with pytest.raises(ValueError, match="NaN"):
        check_finite_image(img)
    with pytest.raises(ValueError, match="finite"):
        EOTSampler(_frames(1), noise_std=float("nan"))
