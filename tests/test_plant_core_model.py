"""The plant with every effect off (the ``matched`` preset) against the controller's own model.

``companion.core.model`` is the paper's eq. (1): Euler angles in a z-up frame whose angular
accelerations are Euler's equations applied to the *Euler-angle* rates. The plant is a rigid body
with body rates and quaternion kinematics. The two agree exactly when a single axis rotates
(then Euler-angle rates are body rates) and differ at second order in the motion otherwise
(the terms psi' sin(theta), theta' sin(phi)... the paper's model leaves out). So three numbers
are kept apart here:

1. integration error: the plant at the production step (dt 0.01 s, 4 RK4 sub-steps) against
   the same plant with 100 sub-steps;
2. structural difference: the finely integrated plant against the finely integrated core model
   (RK4, 100 sub-steps per 0.01 s), from the same state with the same thrusts;
3. the controller's own discretisation (forward Euler at dt, ``Model.step``) against (2)'s core
   solution, for scale.

The frames are converted with ``companion.core.frames`` (in this test only: the plant itself
imports nothing from the core).
"""
import numpy as np
import pytest

from companion.base.config import load
from companion.core.frames import body_to_euler_rates, frd_euler_to_core, ned_to_core
from companion.core.model import Model, rk4_substeps
from sim_bridge.plant import RotorPlant

DT, T_END = 0.01, 5.0


def core_state(pl: RotorPlant) -> np.ndarray:
    phi, theta, psi = frd_euler_to_core(*pl.euler)
    p, q, r = pl.rates_frd
    phid, thetad, psid = body_to_euler_rates(phi, theta, p, -q, -r)
    pos, vel = ned_to_core(pl.position_ned), ned_to_core(pl.velocity_ned)
    return np.array([phi, phid, theta, thetad, psi, psid, pos[0], vel[0], pos[1], vel[1], pos[2], vel[2]])


FREQ_HZ = np.array([0.7, 0.5, 0.3])  # roll, pitch, yaw


def manoeuvre(model: Model, amp: float, axes=(1, 1, 1)):
    """(thrusts [N] per step, initial Euler-angle rates) of a gentle manoeuvre: each angle
    a_k sin(2 pi f_k t) with a = amp * (3, 3, 6) deg about the chosen axes (core frame), by the
    torques J a w^2 sin(w t) the small-angle model needs, allocated with the core's allocation
    matrix, and a collective thrust of hover +-2 amp %."""
    n = int(round(T_END / DT))
    t = (np.arange(n) + 0.5) * DT  # mid-step: the torque held over each step
    a = np.radians([3.0, 3.0, 6.0]) * amp * np.asarray(axes, float)
    w = 2 * np.pi * FREQ_HZ
    J = model.params[2:5]
    W = np.zeros((n, 4))
    W[:, 0] = model.weight * (1.0 + 0.02 * amp * np.sin(2 * np.pi * 0.4 * t))
    W[:, 1:] = -(J * a * w ** 2)[None, :] * np.sin(w[None, :] * t[:, None])
    return W @ np.linalg.pinv(model.A).T, a * w


def fly(man, substeps: int, model: Model):
    u_seq, rates0 = man
    setup = load("plant", "matched")
    setup = type(setup)(setup.preset.model_copy(update={"substeps": substeps}), setup.vehicle, None, None)
    pl = RotorPlant(setup)
    # at zero attitude the core's Euler-angle rates are FLU body rates; FRD flips q and r
    pl.set_state(position_ned=(0.0, 0.0, -5.0), rates_frd=(rates0[0], -rates0[1], -rates0[2]))
    out = [core_state(pl)]
    for u in u_seq:
        pl.step(u / model.u_max, DT)
        out.append(core_state(pl))
    return np.array(out)


def core_fine(man, model: Model, x0):
    u_seq = man[0]
    xs, x = [x0], x0.copy()
    y = np.empty(12)
    for u in u_seq:
        rk4_substeps(x, model.A @ u, model.params, DT / 100, 100, y)
        x = y.copy()
        xs.append(x)
    return np.array(xs)


def core_euler(man, model: Model, x0):
    u_seq = man[0]
    xs, x = [x0], x0.copy()
    for u in u_seq:
        x = model.step(x, u)
        xs.append(x)
    return np.array(xs)


def errors(a, b):
    ang = np.abs(a[:, [0, 2, 4]] - b[:, [0, 2, 4]]).max()
    pos = np.linalg.norm(a[:, [6, 8, 10]] - b[:, [6, 8, 10]], axis=1).max()
    return ang, pos


@pytest.fixture(scope="module")
def flights(model):
    res = {}
    for amp in (1.0, 2.0):
        u = manoeuvre(model, amp)
        prod, fine = fly(u, 4, model), fly(u, 100, model)
        core = core_fine(u, model, fine[0])
        res[amp] = {"prod": prod, "fine": fine, "core": core, "euler": core_euler(u, model, fine[0])}
    return res


def test_matched_belief_is_the_controllers_vehicle(vehicle):
    from sim_bridge.plant import controller_belief

    b = controller_belief(load("plant", "matched")).vehicle
    assert b.mass_kg == vehicle.mass_kg and b.arm_length_m == vehicle.arm_length_m
    assert b.inertia == vehicle.inertia and b.rotors == vehicle.rotors
    assert b.thrust_max_n == pytest.approx(vehicle.thrust_max_n, rel=1e-12)
    assert b.drag_coefficient_m == pytest.approx(vehicle.drag_coefficient_m, rel=1e-12)


def test_integration_error_is_tiny(flights):
    f = flights[1.0]
    ang, pos = errors(f["prod"], f["fine"])
    print(f"integration error (4 vs 100 sub-steps, 5 s): {np.degrees(ang):.2e} deg, {pos:.2e} m")
    assert ang < 1e-7 and pos < 1e-6


def test_structural_difference_is_second_order(flights):
    """Gentle manoeuvre (3 deg roll and pitch, 6 deg yaw): the difference is the kinematic cross
    terms the paper's model leaves out (body rate p = phi' - psi' sin(theta), q = theta' cos(phi)
    + psi' sin(phi) cos(theta), ...), of the order of the products of the angle amplitudes. The
    bound on the angles is twice a_psi (a_phi + a_theta) = 1.26 deg; the position difference is
    that tilt acting on gravity, at most g delta t^2 / 2 over the flight. Doubling the motion must
    quadruple the difference: second order, where a sign or axis mistake would be first order."""
    f1, f2 = flights[1.0], flights[2.0]
    a1, p1 = errors(f1["fine"], f1["core"])
    a2, p2 = errors(f2["fine"], f2["core"])
    motion = np.abs(f1["core"][:, [0, 2, 4]]).max()
    travel = np.linalg.norm(f1["core"][:, [6, 8, 10]] - f1["core"][0, [6, 8, 10]], axis=1).max()
    print(f"structural: {np.degrees(a1):.4f} deg of {np.degrees(motion):.2f} deg, {p1 * 100:.3f} cm of "
          f"{travel:.2f} m; at twice the amplitude x{a2 / a1:.2f} (angle), x{p2 / p1:.2f} (position)")
    assert np.degrees(motion) > 2.0 and travel > 0.3, "the manoeuvre must move the vehicle"
    a = np.radians([3.0, 3.0, 6.0])
    assert a1 < 2.0 * a[2] * (a[0] + a[1])
    assert p1 < 9.81 * a1 * T_END ** 2 / 2
    assert 3.0 < a2 / a1 < 5.0 and 3.0 < p2 / p1 < 5.0
    e_ang, e_pos = errors(f1["euler"], f1["core"])
    print(f"the controller's forward-Euler step against its own exact solution: {np.degrees(e_ang):.4f} deg, "
          f"{e_pos * 100:.3f} cm")


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_single_axis_motion_is_identical(model, axis):
    """Roll, pitch or yaw alone (with thrust changes): Euler-angle rates are body rates, the
    models coincide up to the integration error (so every sign and axis maps right)."""
    axes = np.zeros(3)
    axes[axis] = 1.0
    man = manoeuvre(model, 2.0, axes=axes)
    fine = fly(man, 100, model)
    core = core_fine(man, model, fine[0])
    ang, pos = errors(fine, core)
    assert np.degrees(np.abs(core[:, 2 * axis]).max()) > 5.0
    assert ang < 1e-9 and pos < 1e-8
