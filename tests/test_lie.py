"""SO(3)/SE(3) exp and log: against scipy and torch.matrix_exp, round trips, and the singular points."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.spatial.transform import Rotation

from codesign.geometry import lie
from codesign.geometry.lie import se3_exp, se3_log, skew, so3_exp, so3_left_jacobian, so3_log, vee
from tests.conftest import TOL

AXIS = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64) / math.sqrt(0.98)
SINGULAR = [0.0, 1e-6, math.pi - 1e-6]


def _twist_matrix(xi: torch.Tensor) -> torch.Tensor:
    """4x4 element of se(3) for xi = [rho, w]."""
    out = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype)
    out[..., :3, :3] = skew(xi[..., 3:])
    out[..., :3, 3] = xi[..., :3]
    return out


def test_skew_is_cross_product_and_vee_inverts_it(dtype):
    w, v = torch.randn(10, 3, dtype=dtype), torch.randn(10, 3, dtype=dtype)
    atol, rtol = TOL[dtype]
    torch.testing.assert_close((skew(w) @ v[..., None])[..., 0], torch.linalg.cross(w, v), atol=atol, rtol=rtol)
    torch.testing.assert_close(vee(skew(w)), w, atol=0, rtol=0)


def test_so3_matches_scipy(dtype):
    w = torch.randn(500, 3, dtype=torch.float64) * 1.2
    R_ref = torch.from_numpy(Rotation.from_rotvec(w.numpy()).as_matrix())
    R = so3_exp(w.to(dtype))
    atol = 1e-12 if dtype == torch.float64 else 1e-6
    torch.testing.assert_close(R.double(), R_ref, atol=atol, rtol=0)
    w_ref = torch.from_numpy(Rotation.from_matrix(R_ref.numpy()).as_rotvec())
    torch.testing.assert_close(so3_log(R_ref.to(dtype)).double(), w_ref, atol=atol * 10, rtol=0)


def test_exp_matches_matrix_exp_values_and_gradients():
    xi = (torch.randn(20, 6, dtype=torch.float64) * 0.8).requires_grad_(True)
    T = se3_exp(xi)
    T_ref = torch.linalg.matrix_exp(_twist_matrix(xi))
    torch.testing.assert_close(T, T_ref, atol=1e-12, rtol=0)
    m = torch.randn(20, 4, 4, dtype=torch.float64)
    (g,) = torch.autograd.grad((T * m).sum(), xi)
    (g_ref,) = torch.autograd.grad((T_ref * m).sum(), xi)
    torch.testing.assert_close(g, g_ref, atol=1e-10, rtol=0)
    # The rotation block of se3_exp is so3_exp, its translation is the left Jacobian times rho.
    torch.testing.assert_close(T[..., :3, :3], so3_exp(xi[..., 3:]), atol=0, rtol=0)
    V = so3_left_jacobian(xi[..., 3:])
    torch.testing.assert_close(T[..., :3, 3], (V @ xi[..., :3, None])[..., 0], atol=1e-14, rtol=0)


@pytest.mark.parametrize("theta", [0.0, 1e-6, 1e-3, 0.44, 0.45, 1.0, 2.5, math.pi - 1e-3, math.pi - 1e-6])
def test_round_trips(theta, dtype):
    w = (AXIS * theta).to(dtype)
    xi = torch.cat([torch.tensor([0.02, -0.05, 0.1], dtype=dtype), w])
    # near pi a float32 rotation matrix only fixes the angle to ~sqrt(eps) along the axis; compare matrices there.
    atol = 1e-12 if dtype == torch.float64 else (2e-6 if theta < 3.0 else 1e-3)
    torch.testing.assert_close(so3_log(so3_exp(w)), w, atol=atol, rtol=0)
    torch.testing.assert_close(se3_log(se3_exp(xi)), xi, atol=atol, rtol=0)
    R = so3_exp(w)
    mat_tol = 1e-14 if dtype == torch.float64 else 1e-6
    torch.testing.assert_close(so3_exp(so3_log(R)), R, atol=mat_tol, rtol=0)
    T = se3_exp(xi)
    torch.testing.assert_close(se3_exp(se3_log(T)), T, atol=mat_tol * 10, rtol=0)


def test_round_trip_random_rotations():
    R = torch.from_numpy(Rotation.random(300, random_state=1).as_matrix())
    torch.testing.assert_close(so3_exp(so3_log(R)), R, atol=1e-13, rtol=0)
    assert bool((so3_log(R).norm(dim=-1) <= math.pi + 1e-12).all())


def test_identity_is_exact():
    assert so3_exp(torch.zeros(3)).equal(torch.eye(3))
    assert se3_exp(torch.zeros(5, 6)).equal(torch.eye(4).expand(5, 4, 4))
    assert so3_log(torch.eye(3)).equal(torch.zeros(3))
    assert se3_log(torch.eye(4)).equal(torch.zeros(6))


@pytest.mark.parametrize("theta", SINGULAR)
def test_value_gradient_hessian_finite_at_singular_points(theta):
    w0 = AXIS * theta
    m3 = torch.randn(3, 3, dtype=torch.float64)
    m4 = torch.randn(4, 4, dtype=torch.float64)
    xi0 = torch.cat([torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64), w0])

    def f_exp(w):
        return (so3_exp(w) * m3).sum()

    def f_se3(xi):
        return (se3_exp(xi) * m4).sum()

    def f_log(r):
        return (so3_log(r.reshape(3, 3)) * m3[0]).sum()

    def f_se3_log(t):
        return (se3_log(t.reshape(4, 4)) * m4[0, :3].repeat(2)).sum()

    cases = [(f_exp, w0), (f_se3, xi0), (f_log, so3_exp(w0).reshape(-1)), (f_se3_log, se3_exp(xi0).reshape(-1))]
    for f, x in cases:
        x = x.clone().requires_grad_(True)
        val = f(x)
        (g,) = torch.autograd.grad(val, x)
        H = torch.autograd.functional.hessian(f, x.detach())
        assert torch.isfinite(val) and bool(torch.isfinite(g).all()) and bool(torch.isfinite(H).all()), f.__name__


@pytest.mark.parametrize("theta", [0.0, 1e-6, 0.3, 1.7, math.pi - 1e-3])
def test_gradcheck_and_gradgradcheck(theta):
    w = (AXIS * theta).clone().requires_grad_(True)
    xi = torch.cat([torch.tensor([0.3, -0.1, 0.2], dtype=torch.float64), AXIS * theta]).requires_grad_(True)
    assert torch.autograd.gradcheck(so3_exp, (w,))
    assert torch.autograd.gradgradcheck(so3_exp, (w,))
    assert torch.autograd.gradcheck(se3_exp, (xi,))
    assert torch.autograd.gradgradcheck(se3_exp, (xi,))
    R = so3_exp(AXIS * theta).clone().requires_grad_(True)
    T = se3_exp(xi.detach()).clone().requires_grad_(True)
    assert torch.autograd.gradcheck(so3_log, (R,))
    assert torch.autograd.gradgradcheck(so3_log, (R,))
    assert torch.autograd.gradcheck(se3_log, (T,))
    assert torch.autograd.gradgradcheck(se3_log, (T,))


def test_gradient_at_identity_is_the_generator():
    """d exp(w)/dw at 0 is skew(e_i): the rotation's first-order response a pose optimiser relies on."""
    J = torch.autograd.functional.jacobian(so3_exp, torch.zeros(3, dtype=torch.float64))  # (3, 3, 3)
    for i in range(3):
        torch.testing.assert_close(J[..., i], skew(torch.eye(3, dtype=torch.float64)[i]), atol=0, rtol=0)


def test_series_and_closed_forms_agree_at_the_switch():
    """At the switch the series (used below it) and the closed forms (used above) agree in value and slope."""
    x = torch.tensor(lie._SWITCH_THETA2, dtype=torch.float64, requires_grad=True)
    t = torch.sqrt(x)
    closed = [torch.sin(t) / t, (1 - torch.cos(t)) / x, (t - torch.sin(t)) / (x * t)]
    closed.append((1 - 0.5 * t / torch.tan(0.5 * t)) / x)
    coeffs = [lie._A_COEFFS, lie._B_COEFFS, lie._C_COEFFS, lie._D_COEFFS]
    for c, ref in zip(coeffs, closed):
        ser = lie._horner(x, c)
        assert abs(ser.item() - ref.item()) < 1e-14
        (g_ser,) = torch.autograd.grad(ser, x)
        (g_ref,) = torch.autograd.grad(ref, x, retain_graph=True)
        assert abs(g_ser.item() - g_ref.item()) < 1e-12
    # The log's theta / sin(theta / 2) factor, series against closed form at its own switch.
    v2 = torch.tensor(lie._LOG_SWITCH_V2, dtype=torch.float64)
    qw = torch.sqrt(1 - v2)
    ser = 2 / qw * lie._horner(v2 / qw**2, lie._ATAN_COEFFS)
    ref = 2 * torch.atan2(torch.sqrt(v2), qw) / torch.sqrt(v2)
    assert abs(ser.item() - ref.item()) < 1e-14


def test_log_near_half_turn_keeps_the_axis():
    for theta in [math.pi - 1e-6, math.pi - 1e-9]:
        R = torch.from_numpy(Rotation.from_rotvec((AXIS * theta).numpy()).as_matrix())
        w = so3_log(R)
        torch.testing.assert_close(w, AXIS * theta, atol=1e-8, rtol=0)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="so3_exp: w must have shape"):
        so3_exp(torch.zeros(4))
    with pytest.raises(ValueError, match="se3_exp: xi"):
        se3_exp(torch.zeros(3))
    with pytest.raises(ValueError, match="so3_log: R"):
        so3_log(torch.zeros(4, 4))
    with pytest.raises(ValueError, match="se3_log: T"):
        se3_log(torch.zeros(3, 3))
