"""Known-answer and gradient tests of the hexacopter model (paper section II-A)."""
import numpy as np
import pytest

from companion.core.model import NX, Model, allocation_matrix, deriv, jac_w, jac_x, vjp


def hover_state(z=1.0):
    x = np.zeros(NX)
    x[10] = z
    return x


def test_hover_equilibrium(model):
    u = np.full(6, model.weight / 6)
    xdot = model.f(hover_state(), u)
    assert np.allclose(xdot, 0.0, atol=1e-12)
    assert np.allclose(model.hover_thrust(), model.weight / 6)


def test_hover_trim_compensates_fault(model):
    theta = np.array([0.1, 0.0, 0.3, 0.0, 0.2, 0.05])
    u = model.hover_thrust(theta)
    assert np.allclose(model.f(hover_state(), u, theta), 0.0, atol=1e-12)


def test_allocation_signs(vehicle):
    A = allocation_matrix(vehicle)
    x = hover_state()
    m = Model.from_config(vehicle)
    base = np.full(6, m.weight / 6)
    # motor 1 is on the right (PX4 y = +1): more thrust there lifts the right side -> roll left,
    # which is negative roll (FRD and core agree on roll).
    u = base.copy()
    u[0] += 0.5
    assert m.f(x, u)[1] < 0
    # motor 3 front-left, motor 5 front-right: both front -> nose up: pitch up is negative core theta
    u = base.copy()
    u[[2, 4]] += 0.5
    assert m.f(x, u)[3] < 0
    # CCW rotors (2, 4, 5) yaw the body clockwise seen from above = negative psi (z up)
    u = base.copy()
    u[[1, 3, 4]] += 0.3
    u[[0, 2, 5]] -= 0.3
    assert m.f(x, u)[5] < 0
    assert np.isclose(A[3, 1], -vehicle.drag_coefficient_m)
    # total thrust row is all ones, torques cancel for equal thrust
    assert np.allclose(A[0], 1.0)
    assert np.allclose(A[1:] @ np.ones(6), 0.0, atol=1e-12)


def test_tilt_accelerates_the_right_way(model):
    x = hover_state()
    x[2] = 0.1  # core theta > 0 is nose down (FLU): thrust tilts forward, +x
    assert model.f(x, np.full(6, model.weight / 6))[7] > 0
    x = hover_state()
    x[0] = 0.1  # right side down: accelerates to the right = -y (west is +y)
    assert model.f(x, np.full(6, model.weight / 6))[9] < 0


def _num_jac(fun, x, eps=1e-6):
    f0 = fun(x)
    J = np.zeros((f0.size, x.size))
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        J[:, i] = (fun(x + d) - fun(x - d)) / (2 * eps)
    return J


def test_jacobians_match_central_differences(model, rng):
    for _ in range(5):
        x = rng.normal(0, 0.4, NX)
        u = rng.uniform(1, 6, 6)
        th = rng.uniform(0, 0.5, 6)
        F, B, E = model.jacobians(x, u, th)
        assert np.allclose(F, _num_jac(lambda v: model.step(v, u, th), x), atol=1e-7)
        assert np.allclose(B, _num_jac(lambda v: model.step(x, v, th), u), atol=1e-7)
        assert np.allclose(E, _num_jac(lambda v: model.step(x, u, v), th), atol=1e-7)


def test_vjp_matches_full_jacobians(model, rng):
    for _ in range(5):
        x = rng.normal(0, 0.5, NX)
        w = np.array([15.0, 0.1, -0.2, 0.05]) * rng.uniform(0.5, 1.5)
        lam = rng.normal(size=NX)
        Jx, Jw = np.empty((12, 12)), np.empty((12, 4))
        jac_x(x, w, model.params, Jx)
        jac_w(x, model.params, Jw)
        gx, gw = np.empty(12), np.empty(4)
        vjp(x, w, model.params, lam, gx, gw)
        assert np.allclose(gx, Jx.T @ lam, atol=1e-12)
        assert np.allclose(gw, Jw.T @ lam, atol=1e-12)
        num = _num_jac(lambda v: _d(v, w, model.params), x)
        assert np.allclose(Jx, num, atol=1e-6)


def _d(x, w, p):
    out = np.empty(12)
    deriv(x, w, p, out)
    return out


def test_fault_removes_thrust(model):
    u = np.full(6, 4.0)
    a = model.f(hover_state(), u, np.ones(6))
    assert np.isclose(a[11], -9.81)


def test_hover_allocation_agrees_with_bounded_least_squares(model):
    """The clamping solver of Model.hover_allocation says 'can still hover' exactly when scipy's
    bounded least squares does, over random fault vectors, and is exact where the vehicle hovers."""
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(7)
    w = np.array([model.weight, 0.0, 0.0, 0.0])
    cases = [np.zeros(6), np.r_[1.0, np.zeros(5)], np.full(6, 0.7), np.r_[1.0, 1.0, np.zeros(4)]]
    for th in cases + [rng.uniform(0, 1, 6) for _ in range(200)]:
        u, gap = model.hover_allocation(th)
        assert np.all((u >= model.u_min) & (u <= model.u_max))
        Ae = model.A * (1.0 - th)
        ref = lsq_linear(Ae, w, bounds=(model.u_min, model.u_max), method="bvls")
        gap_ref = np.linalg.norm(Ae @ ref.x - w)
        tol = 1e-3 * model.weight
        assert (gap > tol) == (gap_ref > tol), (th, gap, gap_ref)
        assert gap >= gap_ref - 1e-9
