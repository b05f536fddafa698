"""Umeyama similarity alignment, rotation errors and camera trajectory alignment."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from codesign.geometry.align import align_cameras, apply_similarity, pose_errors, rotation_error_deg, umeyama
from tests.conftest import TOL


def _rot(seed: int, dtype=torch.float64) -> torch.Tensor:
    return torch.from_numpy(Rotation.random(random_state=seed).as_matrix()).to(dtype)


def _points(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 3, generator=g, dtype=torch.float64).to(dtype)


def test_recovers_exact_similarity(dtype):
    src = _points(20, 0, dtype)
    R_true, s_true, t_true = _rot(1, dtype), 2.5, torch.tensor([0.3, -1.0, 4.0], dtype=dtype)
    dst = apply_similarity(src, s_true, R_true, t_true)
    s, R, t = umeyama(src, dst)
    atol, rtol = TOL[dtype]
    tol = dict(atol=100 * atol, rtol=100 * rtol)
    assert s.dtype == R.dtype == t.dtype == dtype
    torch.testing.assert_close(s, torch.tensor(s_true, dtype=dtype), **tol)
    torch.testing.assert_close(R, R_true, **tol)
    torch.testing.assert_close(t, t_true, **tol)
    torch.testing.assert_close(apply_similarity(src, s, R, t), dst, **tol)


def test_rigid_fit_matches_scipy_on_noisy_points():
    """Two implementations: Umeyama without scale vs scipy's Kabsch (Rotation.align_vectors) on centred points."""
    src = _points(50, 2)
    dst = apply_similarity(src, 1.0, _rot(3), torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)) + 0.05 * _points(50, 4)
    s, R, t = umeyama(src, dst, with_scale=False)
    assert s.item() == 1.0
    a, b = src - src.mean(0), dst - dst.mean(0)
    ref, _ = Rotation.align_vectors(b.numpy(), a.numpy())
    np.testing.assert_allclose(R.numpy(), ref.as_matrix(), atol=1e-10)
    torch.testing.assert_close(t, dst.mean(0) - R @ src.mean(0))


def test_scale_is_least_squares_optimum():
    src = _points(30, 5)
    dst = apply_similarity(src, 0.7, _rot(6), torch.zeros(3, dtype=torch.float64)) + 0.1 * _points(30, 7)
    s, R, t = umeyama(src, dst)
    cost = lambda s_: ((apply_similarity(src, s_, R, t - (s_ - s) * (R @ src.mean(0))) - dst) ** 2).sum()  # noqa: E731
    for ds in (1e-3, -1e-3):
        assert cost(s + ds) > cost(s)


def test_reflection_gives_proper_rotation():
    src = _points(10, 8)
    dst = src * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)  # a mirror image: best orthogonal fit is a reflection
    s, R, _ = umeyama(src, dst)
    assert torch.linalg.det(R).item() == pytest.approx(1.0, abs=1e-12)
    torch.testing.assert_close(R.T @ R, torch.eye(3, dtype=torch.float64))
    assert s.item() > 0


def test_coplanar_points_are_fine(dtype):
    src = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [1.0, 1.0, 0.0]], dtype=dtype)
    R_true, t_true = _rot(9, dtype), torch.tensor([1.0, 0.0, -1.0], dtype=dtype)
    s, R, t = umeyama(src, apply_similarity(src, 1.5, R_true, t_true))
    atol, rtol = TOL[dtype]
    torch.testing.assert_close(R, R_true, atol=100 * atol, rtol=100 * rtol)
    assert s.item() == pytest.approx(1.5, rel=1e-5)
    # exactly three points also determine the similarity
    s3, R3, _ = umeyama(src[:3], apply_similarity(src[:3], 1.5, R_true, t_true))
    torch.testing.assert_close(R3, R_true, atol=100 * atol, rtol=100 * rtol)


@pytest.mark.parametrize(
    "src, match",
    [
        (torch.zeros(2, 3, dtype=torch.float64), "at least 3"),
        (torch.tensor([[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [-3, -3, -3]], dtype=torch.float64), "collinear"),
        (torch.ones(5, 3, dtype=torch.float64), "collinear or coincident"),
        (torch.tensor([[0.0, 0, 0], [1, 0, 0], [1e-14, 1e-14, 0], [2, 0, 1e-14]], dtype=torch.float64), "collinear"),
        (torch.zeros(4, 2, dtype=torch.float64), r"\(N, 3\)"),
    ],
    ids=["two-points", "collinear", "duplicated", "near-collinear", "bad-shape"],
)
def test_degenerate_inputs_raise(src, match):
    with pytest.raises(ValueError, match=match):
        umeyama(src, src + 1.0)


def test_degenerate_dst_raises():
    src = _points(5, 10)
    with pytest.raises(ValueError, match="dst"):
        umeyama(src, torch.zeros_like(src))


def test_rotation_error_deg(dtype):
    R = _rot(11, dtype)
    assert rotation_error_deg(R, R).item() == pytest.approx(0.0, abs=1e-4 if dtype == torch.float32 else 1e-10)
    I = torch.eye(3, dtype=dtype)
    assert rotation_error_deg(I, I).item() == 0.0
    for angle in (1e-6, 0.3, 1.0, np.pi - 1e-3, np.pi):
        Q = torch.from_numpy(Rotation.from_rotvec(angle * np.array([0.6, 0.0, 0.8])).as_matrix()).to(dtype)
        err = rotation_error_deg(R, R @ Q).item()
        rel = 1e-3 if dtype == torch.float32 else 1e-8
        assert err == pytest.approx(np.degrees(angle), rel=rel, abs=1e-5 if dtype == torch.float32 else 1e-12)
    # batched
    assert rotation_error_deg(R.expand(4, 3, 3), R.expand(4, 3, 3)).shape == (4,)


def _cameras(n: int, dtype) -> torch.Tensor:
    """Cameras on a ring looking at the origin (the usual object capture)."""
    c2w = torch.zeros(n, 4, 4, dtype=torch.float64)
    for i in range(n):
        a = 2 * np.pi * i / n
        c = np.array([3 * np.cos(a), 3 * np.sin(a), 1.0 + 0.2 * np.sin(3 * a)])
        z = c / np.linalg.norm(c)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        c2w[i, :3, :3] = torch.from_numpy(np.stack([x, np.cross(z, x), z], 1))
        c2w[i, :3, 3] = torch.from_numpy(c)
        c2w[i, 3, 3] = 1.0
    return c2w.to(dtype)


def test_align_cameras_undoes_a_similarity(dtype):
    true = _cameras(8, dtype)
    s0, R0, t0 = 0.4, _rot(12, dtype), torch.tensor([5.0, -2.0, 1.0], dtype=dtype)
    est = true.clone()
    est[:, :3, :3] = R0 @ true[:, :3, :3]
    est[:, :3, 3] = apply_similarity(true[:, :3, 3], s0, R0, t0)
    aligned, (s, R, t) = align_cameras(est, true)
    rot, trans = pose_errors(aligned, true)
    assert rot.max().item() < (1e-2 if dtype == torch.float32 else 1e-8)
    assert trans.max().item() < (1e-4 if dtype == torch.float32 else 1e-10)
    assert s.item() == pytest.approx(1 / s0, rel=1e-5)
    # aligned poses stay rigid
    Rs = aligned[:, :3, :3]
    torch.testing.assert_close(Rs.transpose(-1, -2) @ Rs, torch.eye(3, dtype=dtype).expand(8, 3, 3), atol=1e-5, rtol=0)


def test_align_cameras_reports_perturbation():
    true = _cameras(10, torch.float64)
    est = true.clone()
    bump = torch.from_numpy(Rotation.from_rotvec([0.0, np.radians(2.0), 0.0]).as_matrix())
    est[3, :3, :3] = est[3, :3, :3] @ bump  # only orientation: the centres still align exactly
    aligned, _ = align_cameras(est, true)
    rot, trans = pose_errors(aligned, true)
    assert rot[3].item() == pytest.approx(2.0, rel=1e-9)
    assert rot[torch.arange(10) != 3].max().item() < 1e-9 and trans.max().item() < 1e-9


def test_align_cameras_rejects_collinear_centres():
    c2w = torch.eye(4, dtype=torch.float64).repeat(4, 1, 1)
    c2w[:, 0, 3] = torch.arange(4.0)
    with pytest.raises(ValueError, match="collinear"):
        align_cameras(c2w, c2w)
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        align_cameras(c2w[:, :3], c2w[:, :3])
