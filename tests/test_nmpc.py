"""NMPC: exact gradients, bad input, step response, closed-loop lemniscate (paper section II-C)."""
import math

import numpy as np
import pytest

from companion.base.config import dump, load, NMPCConfig
from companion.core.nmpc import NMPC, SolveStatus
from companion.experiments.flight import fly


def _cfg(**kw):
    base = dump(load("controller", "default"))
    base.update(kw)
    return NMPCConfig(**base)


@pytest.mark.parametrize("tau", [0.0, 0.03])
@pytest.mark.parametrize("kw", [dict(), dict(horizon_nc=3, horizon_np=30, state_constraint="first"),
                                dict(reference_preview=False, r_rate=1.0),
                                dict(horizon_nc=2, horizon_np=40, w_allocation=1.5)])
def test_gradient_matches_central_differences(model, rng, kw, tau):
    mpc = NMPC(model, _cfg(**kw))
    mpc.set_motor_lag(tau)
    x0 = np.zeros(12)
    x0[[0, 1, 2, 3, 5, 7, 9, 10, 11]] = rng.normal(0, 0.3, 9)
    x0[10] = 1.0
    u_prev = model.hover_thrust() + rng.normal(0, 0.2, 6)
    theta = rng.uniform(0, 0.3, 6)
    ref = np.column_stack([np.zeros(mpc.cfg.horizon_np), np.linspace(0, 1, mpc.cfg.horizon_np),
                           np.linspace(0, -0.5, mpc.cfg.horizon_np), np.full(mpc.cfg.horizon_np, 1.5)])
    for _ in range(3):
        z = np.tile(model.hover_thrust(), mpc.cfg.horizon_nc) + rng.normal(0, 0.3, mpc.nz)
        g = np.empty(mpc.nz)
        mpc.cost(z, x0, u_prev, theta, ref, g)
        num = np.empty(mpc.nz)
        h = 1e-6
        for i in range(mpc.nz):
            d = np.zeros(mpc.nz)
            d[i] = h
            num[i] = (mpc.cost(z + d, x0, u_prev, theta, ref) - mpc.cost(z - d, x0, u_prev, theta, ref)) / (2 * h)
        assert np.allclose(g, num, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(num).max()))


def test_cost_is_zero_grad_at_hover_on_reference(model):
    mpc = NMPC(model, _cfg(w_state_soft=0.0, w_rate_soft=0.0))
    x0 = np.zeros(12)
    x0[10] = 2.0
    u = model.hover_thrust()
    g = np.empty(6)
    J = mpc.cost(u, x0, u, np.zeros(6), np.array([0, 0, 0, 2.0]), g)
    # zero up to the allocation projector's regularisation (1e-12 of the trace)
    assert J == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(g, 0.0, atol=1e-9)


@pytest.mark.parametrize("bad", ["state", "ref", "theta", "u_prev"])
def test_non_finite_input_gives_fallback(model, bad):
    mpc = NMPC(model, _cfg())
    x0 = np.zeros(12)
    x0[10] = 1
    args = dict(x0=x0, u_prev=model.hover_thrust(), theta=np.zeros(6), ref=np.array([0, 0, 0, 1.0]))
    key = {"state": "x0", "ref": "ref", "theta": "theta", "u_prev": "u_prev"}[bad]
    a = args[key].copy()
    a[0] = math.nan if bad != "ref" else math.inf
    args[key] = a
    res = mpc.solve(**args)
    assert res.status is SolveStatus.INVALID_INPUT and not res.usable
    assert np.all(np.isfinite(res.u))
    assert np.all((res.u >= model.u_min) & (res.u <= model.u_max))


def test_wrong_reference_shape_is_reported(model):
    mpc = NMPC(model, _cfg())
    res = mpc.solve(np.zeros(12), model.hover_thrust(), np.zeros(6), np.zeros((3, 4)))
    assert res.status is SolveStatus.INVALID_INPUT and "reference" in res.message


def test_time_budget_is_respected(model):
    mpc = NMPC(model, _cfg(max_eval=100000, ftol_rel=1e-15, xtol_rel=1e-15))
    x0 = np.zeros(12)
    x0[10] = 1.0
    res = mpc.solve(x0, model.hover_thrust(), np.zeros(6), np.array([0, 3.0, 3.0, 3.0]), budget_ms=0.2)
    assert res.usable and np.all(np.isfinite(res.u))
    # the guard allows one SLSQP iteration past the deadline at most; generous for shared machines
    assert res.solve_ms < 50


def test_step_response_settles(model):
    scn = load("scenario", "hover")  # from 1 m to a 2 m hover
    res = fly(scn, load("controller", "default"))
    a = res.arrays
    z = a["x"][:, 10]
    assert not res.summary["crashed"]
    assert abs(z[-1] - 2.0) < 0.05
    assert np.all(np.abs(z[-200:] - 2.0) < 0.05)  # settled over the last 2 s
    assert np.max(z) < 2.5  # bounded overshoot


def test_closed_loop_lemniscate(model):
    res = fly(load("scenario", "lemniscate"), load("controller", "default"))
    s = res.summary
    assert not s["crashed"]
    assert s["rmse_xyz_m"] <= 0.3
    assert s["status_counts"]["failed"] == 0 and s["status_counts"]["invalid_input"] == 0
    # yaw held too (q_psi = 1 had let it limit-cycle at +-1.3 rad while x y z tracked)
    assert np.max(np.abs(res.arrays["x"][:, 4])) < 0.2


def _problems(model, rng, n=12):
    """Varied problems: tilted, moving states, faults up to 0.6 on one motor, references near and
    far (the far ones push motors onto their thrust bounds)."""
    out = []
    for k in range(n):
        x0 = np.zeros(12)
        x0[[0, 1, 2, 3, 5, 7, 9, 11]] = rng.normal(0, 0.15, 8)
        x0[10] = 1.0
        theta = np.zeros(6)
        theta[k % 6] = rng.uniform(0, 0.6)
        far = 6.0 if k % 3 == 0 else 0.5
        ref = np.array([0.0, rng.normal(0, far), rng.normal(0, far), 1.0 + abs(rng.normal(0, far))])
        u_prev = model.hover_thrust(theta) + rng.normal(0, 0.1, 6)
        out.append((x0, u_prev, theta, ref))
    return out


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_c_api_and_python_api_solve_the_same_problem(model, rng, preset):
    """The compiled-callback path drives the same NLopt SLSQP on the same functions: same optima."""
    base = dump(load("controller", preset))
    c_mpc = NMPC(model, NMPCConfig(**base))
    py_mpc = NMPC(model, NMPCConfig(**(base | {"nlopt_api": "python"})))
    assert c_mpc.nlopt_api == "c" and py_mpc.nlopt_api == "python"
    hit_bound = False
    for x0, u_prev, theta, ref in _problems(model, rng):
        rc = c_mpc.solve(x0, u_prev, theta, ref, budget_ms=math.inf)
        rp = py_mpc.solve(x0, u_prev, theta, ref, budget_ms=math.inf)
        assert rc.usable and rp.usable
        assert np.all((rc.u >= model.u_min) & (rc.u <= model.u_max))
        # the optimum, not the path: the C path may skip the bound rows, so iterates can differ
        assert rc.cost <= rp.cost + 1e-6 * max(1.0, abs(rp.cost))
        assert np.allclose(rc.u, rp.u, atol=2e-3), (rc.u, rp.u)
        hit_bound |= bool(np.any(rc.u >= model.u_max - 1e-6) or np.any(rc.u <= model.u_min + 1e-6))
    assert hit_bound, "no problem reached a thrust bound: the bounded path went untested"


def test_bound_rows_are_restored_when_the_optimum_leaves_the_bounds(model):
    """From a warm start clear of the bounds, a far reference drives a motor to u_max: the solve
    without the bound rows leaves the bounds, is repeated with them, and the answer respects them."""
    mpc = NMPC(model, _cfg())
    x0 = np.zeros(12)
    x0[10] = 1.0
    theta = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.6])
    u = model.hover_thrust(theta)
    for _ in range(60):  # climb hard towards 30 m with a 0.6 fault: thrust saturates
        r = mpc.solve(x0, u, theta, np.array([0.0, 0.0, 0.0, 30.0]), budget_ms=math.inf)
        assert r.usable and np.all((r.u >= model.u_min) & (r.u <= model.u_max))
        u = r.u
    assert np.max(u) == pytest.approx(model.u_max, abs=1e-6)
    assert mpc.n_bound_resolves >= 1


def test_copies_own_their_solver_data(model, rng):
    """deepcopy/pickle give a controller with its own C problem (no shared data block)."""
    import copy
    import pickle

    mpc = NMPC(model, _cfg())
    probs = _problems(model, rng, 4)
    mpc.solve(*probs[0], budget_ms=math.inf)
    twin = copy.deepcopy(mpc)
    thawed = pickle.loads(pickle.dumps(mpc))
    a = mpc.solve(*probs[1], budget_ms=math.inf)
    b = twin.solve(*probs[1], budget_ms=math.inf)
    c = thawed.solve(*probs[1], budget_ms=math.inf)
    assert np.array_equal(a.u, b.u) and np.array_equal(a.u, c.u)
    assert twin._c_problem().D.ctypes.data != mpc._c_problem().D.ctypes.data


def test_null_projector_is_the_fault_aware_null_space(model, rng):
    """w P with P the orthogonal projector onto the commands the fault-aware allocation maps to no
    wrench: P Ae' = 0, P P = P, P symmetric, and 1/2 u' (w P) u the distance to the minimum-norm
    command of the same wrench."""
    from companion.core.nmpc import null_projector

    for theta in (np.zeros(6), rng.uniform(0, 0.7, 6), np.array([1.0, 0, 0, 0, 0, 0])):
        omt = 1.0 - np.clip(theta, 0.0, 0.99)
        P = np.empty((6, 6))
        null_projector(model.A, omt, 1.0, P)
        Ae = model.A * omt
        assert np.allclose(P @ Ae.T, 0.0, atol=1e-6)
        assert np.allclose(P @ P, P, atol=1e-6) and np.allclose(P, P.T, atol=1e-9)
        u = rng.uniform(0, 8, 6)
        u_min_norm = np.linalg.pinv(Ae) @ (Ae @ u)
        assert 0.5 * u @ P @ u == pytest.approx(0.5 * np.sum((u - u_min_norm) ** 2), rel=1e-6)


def test_allocation_term_pulls_the_null_space_back_and_keeps_the_wrench(model):
    """From a command that is off along the allocation's null space (motors 3, 4 low and 5, 6 high:
    the same wrench as the hover trim), the NMPC with the allocation term moves back towards the
    even split, at most at its rate bound, and without it leaves the null space where it is."""
    x0 = np.zeros(12)
    x0[10] = 2.0
    ref = np.array([0.0, 0.0, 0.0, 2.0])
    trim = model.hover_thrust()
    off = np.array([0.0, 0.0, -0.5, -0.5, 0.5, 0.5])
    assert np.allclose(model.A @ off, 0.0, atol=1e-12)
    for w, moves in ((1.0, True), (0.0, False)):
        mpc = NMPC(model, _cfg(w_allocation=w, excitation={"mode": "off"}))
        u = trim + off
        mpc.reset(u)
        for _ in range(30):
            u = mpc.solve(x0, u, np.zeros(6), ref, budget_ms=math.inf).u
        left = np.abs(u - trim).max()
        if moves:
            assert left < 0.5 * 0.5, f"null-space offset still {left:.3f} N after 30 steps: {u}"
        else:
            assert left > 0.4, f"without the term the null space should stay put, got {u}"
        assert np.allclose(model.A @ u, model.A @ trim, atol=0.05)


def test_default_preset_hovers_without_chatter(model):
    """With the true state in hover the commands stay near the trim and do not chatter: the NMPC's
    rate terms reference its own move, so the designed excitation is all that moves the motors
    (measured with the applied command as the rate reference: 0.5 N std and motors 0.8 N apart)."""
    scn = load("scenario", "hover")
    r = fly(scn, load("controller", "default"), estimator="truth")
    u = r.arrays["u"][r.arrays["t"] >= 2.0]
    amp = load("controller", "default").excitation.amplitude_n
    assert u.std(axis=0).max() < amp, f"per-motor std {u.std(axis=0)} (excitation amplitude {amp} N)"
    assert np.abs(u.mean(axis=0) - model.hover_thrust()).max() < 0.05, f"mean commands {u.mean(axis=0)}"


@pytest.mark.parametrize("nc", [1, 3])
def test_motor_lag_weights_are_the_first_order_filter(nc):
    """Row i of the weights gives the thrust over predicted step i: the commands of the blocks
    through f_i = f_{i-1} + alpha (u_b(i) - f_{i-1}) from the thrust acting now."""
    from companion.core.nmpc.kernels import motor_lag_weights

    npred, dt, tau = 40, 0.01, 0.03
    lag = motor_lag_weights(npred, nc, dt, tau)
    np.testing.assert_allclose(lag.sum(axis=1), 1.0, atol=1e-12)
    rng = np.random.default_rng(3)
    u, f0 = rng.normal(size=nc), rng.normal()
    alpha = 1.0 - math.exp(-dt / tau)
    f = f0
    for i in range(npred):
        f += alpha * (u[min(i, nc - 1)] - f)
        assert lag[i, :nc] @ u + lag[i, nc] * f0 == pytest.approx(f, abs=1e-12)
    none = motor_lag_weights(npred, nc, dt, 0.0)  # no lag: each step its own block, exactly
    assert set(np.unique(none)) == {0.0, 1.0} and np.all(none[:, nc] == 0.0)


def test_motor_lag_refuses_bad_values(model):
    mpc = NMPC(model, _cfg())
    for bad in (-0.01, math.nan, math.inf):
        with pytest.raises(ValueError, match="motor time constant"):
            mpc.set_motor_lag(bad)


def test_motor_lag_slows_the_predicted_response(model):
    """With the lag predicted, the first predicted step moves less towards a new command (the
    thrust acting now is the old one), and a solve still returns a finite in-range command."""
    x0 = np.zeros(12)
    x0[10] = 1.0
    hover = model.hover_thrust()
    u = hover.copy()
    u[0] += 1.0  # a roll command
    free, lagged = NMPC(model, _cfg()), NMPC(model, _cfg())
    lagged.set_motor_lag(0.03)
    ref = np.array([0.0, 0.0, 0.0, 1.0])
    r0 = free.solve(x0, hover, np.zeros(6), ref, budget_ms=math.inf)
    r1 = lagged.solve(x0, hover, np.zeros(6), ref, budget_ms=math.inf, u_now=hover)
    assert r0.usable and r1.usable and np.all(np.isfinite(r1.u))
    assert np.all(r1.u >= model.u_min) and np.all(r1.u <= model.u_max)
    from companion.core.nmpc.kernels import _finish

    omt, w0 = np.ones(6), model.A @ hover
    lag = lagged._lag
    _, _, x_free = _finish(u, x0, omt, model.A, model.params, model.dt, model.u_min, model.u_max, 1.0, 0.0, w0)
    _, _, x_lag = _finish(u, x0, omt, model.A, model.params, model.dt, model.u_min, model.u_max, lag[0, 0],
                          lag[0, 1], w0)
    assert 0 < abs(x_lag[1]) < abs(x_free[1])  # the roll rate after one step


def test_the_tilt_bound_is_set_in_both_solver_paths_and_restored_exactly(model):
    mpc = NMPC(model, _cfg())
    py = NMPC(model, _cfg().model_copy(update={"nlopt_api": "python"}))
    for m in (mpc, py):
        m.solve(np.zeros(12), model.hover_thrust(), np.zeros(6), np.array([0.0, 0.0, 0.0, 1.0]), budget_ms=math.inf)
        own = m.sb.copy()
        m.set_tilt_bound(25.0)
        assert m.sb[0] == m.sb[1] == pytest.approx(math.radians(25.0)) and np.array_equal(m.sb[2:], own[2:])
        blocks = [b.v for b in (m._capi, m._block) if b is not None]
        assert blocks and all(np.array_equal(v["sb"], m.sb) for v in blocks)
        m.set_tilt_bound(None)
        assert np.array_equal(m.sb, own) and all(np.array_equal(v["sb"], own) for v in blocks)
        for bad in (0.0, 90.0, -5.0, math.nan, math.inf):
            with pytest.raises(ValueError, match="tilt bound"):
                m.set_tilt_bound(bad)
        assert np.array_equal(m.sb, own)


@pytest.mark.parametrize("api", ["c", "python"])
def test_the_acting_wrench_survives_a_new_preconditioner(model, api):
    """The solve's data hold the wrench of the thrusts acting now (u_now through the lag) on every
    solve, also on one where theta moved enough to make the preconditioner again (its Hessian
    is the cost's at a hover, whose own acting wrench must not take the solve's place)."""
    mpc = NMPC(model, _cfg(horizon_nc=2, nlopt_api=api))
    mpc.set_motor_lag(0.03)
    x0 = np.zeros(12)
    x0[10] = 1.0
    ref = np.array([0.0, 0.0, 0.0, 1.0])
    hover = model.hover_thrust()
    acting = hover + np.array([1.0, -0.5, 0.3, 0.0, -0.8, 0.6])
    for theta in (np.zeros(6), np.array([0.2, 0.0, 0.0, 0.1, 0.0, 0.0])):  # the second: a new preconditioner
        pre = mpc._pre
        res = mpc.solve(x0, hover, theta, ref, budget_ms=math.inf, u_now=acting)
        assert res.usable
        blk = mpc._capi.block if api == "c" else mpc._block
        want = model.A @ ((1.0 - theta) * acting)
        assert np.allclose(blk.v["w0"], want, rtol=0, atol=1e-12), \
            f"theta {theta}: the block's acting wrench {blk.v['w0']}, the thrusts acting give {want}"
    assert mpc._pre is not pre, "the second solve did not make a new preconditioner"


@pytest.mark.parametrize("api", ["c", "python"])
def test_optional_inputs_that_are_not_usable_are_read_as_absent(model, api):
    """u_now and the disturbance are optional: not given, non-finite or mis-shaped, the solve
    predicts from the last command and with no disturbance (the data it hands NLopt say so); a
    finite one is used as given, the acting thrusts within the thrust bounds."""
    mpc = NMPC(model, _cfg(nlopt_api=api))
    x0 = np.zeros(12)
    x0[10] = 1.0
    ref = np.array([0.0, 0.0, 0.0, 1.0])
    theta = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    u_prev = model.hover_thrust() + 0.5
    omt = 1.0 - theta
    for u_now in (None, np.full(6, np.nan), np.ones(5), np.ones((1, 6)), [1.0] * 5 + [math.inf]):
        for dist in (None, np.array([0.1, np.nan, 0.0]), np.zeros(2), np.ones((3, 1))):
            res = mpc.solve(x0, u_prev, theta, ref, budget_ms=math.inf, disturbance=dist, u_now=u_now)
            blk = mpc._capi.block if api == "c" else mpc._block
            assert res.usable, (u_now, dist, res.message)
            assert np.array_equal(blk.v["w0"], model.A @ (omt * u_prev)), (u_now, blk.v["w0"])
            assert np.array_equal(blk.v["p"][6:9], np.zeros(3)), (dist, blk.v["p"][6:9])
    big = np.full(6, 2 * model.u_max)
    mpc.solve(x0, u_prev, theta, ref, budget_ms=math.inf, disturbance=[0.5, -0.2, 1.0], u_now=big)
    blk = mpc._capi.block if api == "c" else mpc._block
    assert np.array_equal(blk.v["p"][6:9], [0.5, -0.2, 1.0])
    assert np.array_equal(blk.v["w0"], model.A @ (omt * np.full(6, model.u_max)))


# The estimate after a 0.2 s stall of the live loop on the realistic plant (the plant flew the held
# command meanwhile): rolling left at 3.4 rad/s, 0.37 rad down; the controller's belief of that
# vehicle, its two-move NMPC predicting the 30 ms lag.
_STALLED_X0 = [-0.371, -3.3723, -0.1757, -1.8566, 0.0374, 0.2208, -0.0136, -0.0431, -0.0031, 0.0518, 1.9917, -0.1457]
_STALLED_THETA = [0.0374, 0.0509, 0.0527, 0.0635, 0.0757, 0.0635]
_STALLED_U = [3.218, 2.065, 2.571, 2.717, 3.095, 2.147]


@pytest.mark.parametrize("multistart", [False, True])
def test_far_from_the_hover_the_plan_turns_the_vehicle_back(multistart):
    """From the warm start SLSQP converged to a roll torque that turned the vehicle further over
    (-0.3 N m, cost 1724) and the vehicle tumbled; the second start (the attitude loop's thrusts)
    finds the plan that turns it back, at a quarter of the cost."""
    from companion.core.model import Model
    from sim_bridge.plants import controller_vehicle

    model = Model.from_config(controller_vehicle("realistic", load("vehicle", "hexacopter")))
    extra = ({"multistart_rate_radps": 1.5, "multistart_tilt_deg": 30.0} if multistart
             else {"multistart_rate_radps": None, "multistart_tilt_deg": None})
    nmpc = NMPC(model, _cfg(horizon_nc=2, r_rate=0.3, **extra))
    nmpc.set_motor_lag(0.03)
    u_prev = np.array(_STALLED_U)
    nmpc.reset(u_prev)
    res = nmpc.solve(np.array(_STALLED_X0), u_prev, np.array(_STALLED_THETA), np.array([0.0, 0.0, 0.0, 2.0]),
                     budget_ms=math.inf, u_now=u_prev)
    roll_torque = float((model.A @ res.u)[1])
    assert res.usable, res
    if multistart:
        assert nmpc.n_multistarts == 1 and nmpc.n_recovery_won == 1, (nmpc.n_multistarts, nmpc.n_recovery_won)
        assert roll_torque > 2.0 and res.cost < 0.5 * 1724, (roll_torque, res.cost, res.u)
    else:  # what flew before: the warm start's minimum
        assert nmpc.n_multistarts == 0 and roll_torque < 0.0 and res.cost > 1500, (roll_torque, res.cost, res.u)


def test_a_plan_that_turns_back_is_solved_once(model):
    """With the second start on and beyond its thresholds, a first plan whose torque turns the
    vehicle back is flown as it is;
    one that turns it further over is solved again, and a second start that finds the same minimum
    leaves the warm start's plan (bit for bit)."""
    x0 = np.zeros(12)
    x0[10] = 1.0
    x0[1] = 2.0  # rolling at 2 rad/s: beyond the default preset's 1.5
    hover = model.hover_thrust()
    ref = np.array([0.0, 0.0, 0.0, 1.0])
    on = {"multistart_rate_radps": 1.5, "multistart_tilt_deg": 30.0}
    a = NMPC(model, _cfg(multistart_rate_radps=None, multistart_tilt_deg=None))  # no second start
    ra = a.solve(x0, hover, np.zeros(6), ref, budget_ms=math.inf)
    b = NMPC(model, _cfg(**on))
    rb = b.solve(x0, hover, np.zeros(6), ref, budget_ms=math.inf)
    assert (model.A @ rb.u)[1] < 0.0 and b.n_multistarts == 0  # it turns back: one solve
    assert np.array_equal(ra.u, rb.u)
    # the same state, the plan judged against a loop that wants the other way: solved twice
    c = NMPC(model, _cfg(**on))
    c._recovery_torque = lambda x: (1.0, 0.0)
    rc = c.solve(x0, hover, np.zeros(6), ref, budget_ms=math.inf)
    assert c.n_multistarts == 1 and c.n_recovery_won == 0, (c.n_multistarts, c.n_recovery_won)
    assert np.array_equal(ra.u, rc.u) and np.array_equal(a._z, c._z)


def test_the_recovery_start_leaves_a_lost_rotor_off_and_stays_in_bounds(model):
    nmpc = NMPC(model, _cfg(multistart_rate_radps=1.5))
    lost = np.array([False, False, True, False, False, False])
    nmpc.set_lost(lost)
    x0 = np.zeros(12)
    x0[0], x0[1], x0[3] = -0.6, -5.0, 4.0
    u = nmpc.recovery_start(x0, np.zeros(6))
    assert u[2] == model.u_min and np.all(u >= model.u_min) and np.all(u <= model.u_max), u
    assert (model.A @ u)[1] > 0.0 and (model.A @ u)[2] < 0.0, model.A @ u  # against both rates
