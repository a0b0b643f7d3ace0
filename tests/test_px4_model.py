"""The model of PX4 SIH's quadrotor (configs/vehicles/px4_sih_quad.yaml): four motors in PX4's
order and the linear drag of SIH_KDV, through the n-motor generic model, estimator Jacobians and
NMPC gradient (no firmware needed)."""
import numpy as np
import pytest

from companion.base.config import dump, load, NMPCConfig
from companion.core.model import NX, Model, deriv, jac_w, jac_x, vjp
from companion.core.nmpc import NMPC


@pytest.fixture(scope="module")
def quad():
    return Model.from_config(load("vehicle", "vehicles/px4_sih_quad.yaml"))


def _num_jac(fun, x, eps=1e-6):
    J = np.empty((len(fun(x)), len(x)))
    for i in range(len(x)):
        d = np.zeros_like(x)
        d[i] = eps
        J[:, i] = (fun(x + d) - fun(x - d)) / (2 * eps)
    return J


def test_sih_quad_geometry_and_hover(quad):
    assert quad.n_motors == 4 and quad.params[5] == pytest.approx(1.0)
    # PX4 quad X order: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW
    assert np.allclose(quad.A[1], [-0.2, 0.2, 0.2, -0.2])  # roll (FLU): right rotors roll it left-down
    assert np.allclose(quad.A[2], [-0.2, 0.2, -0.2, 0.2])  # pitch: front rotors pitch the nose up
    assert np.allclose(quad.A[3], [-0.02, -0.02, 0.02, 0.02])  # b = SIH_Q_MAX / SIH_T_MAX
    u = quad.hover_thrust()
    assert np.allclose(u, 9.81 / 4) and np.allclose(quad.f(np.zeros(NX), u), 0.0, atol=1e-12)


def test_linear_drag_slows_the_vehicle(quad):
    x = np.zeros(NX)
    x[[7, 9, 11]] = [2.0, -1.0, 0.5]
    acc = quad.f(x, quad.hover_thrust())[[7, 9, 11]]
    assert np.allclose(acc, -1.0 * np.array([2.0, -1.0, 0.5]) / 1.0)  # -SIH_KDV v / SIH_MASS


def test_jacobians_with_drag_match_central_differences(quad, rng):
    for _ in range(5):
        x = rng.normal(0, 0.4, NX)
        u = rng.uniform(1, 4, 4)
        th = rng.uniform(0, 0.5, 4)
        F, B, E = quad.jacobians(x, u, th)
        assert np.allclose(F, _num_jac(lambda v: quad.step(v, u, th), x), atol=1e-7)
        assert np.allclose(B, _num_jac(lambda v: quad.step(x, v, th), u), atol=1e-7)
        w = np.array([10.0, 0.1, -0.2, 0.05])
        lam = rng.normal(size=NX)
        Jx, Jw = np.empty((12, 12)), np.empty((12, 4))
        jac_x(x, w, quad.params, Jx)
        jac_w(x, quad.params, Jw)
        gx, gw = np.empty(12), np.empty(4)
        vjp(x, w, quad.params, lam, gx, gw)
        assert np.allclose(gx, Jx.T @ lam, atol=1e-12) and np.allclose(gw, Jw.T @ lam, atol=1e-12)

        def d(v):
            out = np.empty(12)
            deriv(v, w, quad.params, out)
            return out
        assert np.allclose(Jx, _num_jac(d, x), atol=1e-6)


def test_nmpc_gradient_with_drag_matches_central_differences(quad, rng):
    mpc = NMPC(quad, NMPCConfig(**dump(load("controller", "default"))))
    x0 = np.zeros(12)
    x0[[0, 1, 2, 3, 5, 7, 9, 11]] = rng.normal(0, 0.3, 8)
    x0[10] = 1.0
    u_prev = quad.hover_thrust() + rng.normal(0, 0.2, 4)
    theta = rng.uniform(0, 0.3, 4)
    n = mpc.cfg.horizon_np
    ref = np.column_stack([np.zeros(n), np.linspace(0, 1, n), np.linspace(0, -0.5, n), np.full(n, 1.5)])
    z = np.tile(quad.hover_thrust(), mpc.cfg.horizon_nc) + rng.normal(0, 0.3, mpc.nz)
    g = np.empty(mpc.nz)
    mpc.cost(z, x0, u_prev, theta, ref, g)
    num = np.empty(mpc.nz)
    for i in range(mpc.nz):
        dz = np.zeros(mpc.nz)
        dz[i] = 1e-6
        num[i] = (mpc.cost(z + dz, x0, u_prev, theta, ref) - mpc.cost(z - dz, x0, u_prev, theta, ref)) / 2e-6
    assert np.allclose(g, num, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(num).max()))
    # the C API path solves the same problem with the drag (its parameter block carries it)
    res = mpc.solve(x0, u_prev, theta, ref)
    assert res.usable and res.u.shape == (4,) and np.all(np.isfinite(res.u))


@pytest.mark.parametrize("kind", ["ekf", "aekf"])
def test_estimators_take_four_motors(quad, kind):
    from companion.assemble import estimator_for

    est, cfg = estimator_for(kind, quad)
    x0 = np.zeros(NX)
    x0[10] = 1.0
    est.reset(x0)
    u = quad.hover_thrust()
    y = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    for _ in range(20):
        x, th = est.step(y, u)
    assert x.shape == (NX,) and th.shape == (4,) and np.all(np.isfinite(x)) and np.all(np.isfinite(th))
    assert abs(x[10] - 1.0) < 0.05
