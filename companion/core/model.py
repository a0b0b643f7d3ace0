"""Hexacopter model of the paper (section II-A) in its z-up frame, with analytic Jacobians.

State (paper eq. 1), indices in brackets::

    X = [phi(0) phid(1) theta(2) thetad(3) psi(4) psid(5) x(6) xd(7) y(8) yd(9) z(10) zd(11)]

Frames: world x north, y west, z up (NWU); body x forward, y left, z up (FLU), Euler ZYX. The
MAVLink side is NED/FRD; :mod:`companion.core.frames` converts (roll is the same, pitch and yaw
change sign).

Inputs are the motor thrusts u = [F1..Fn] in newtons, in PX4's motor order. The actuator fault
theta_i in [0, 1] is a loss of effectiveness: the vehicle receives (1 - theta_i) u_i.

The rotor thrusts reach the body through the allocation matrix ``A`` (4 x n), rows
``[T, tau_phi, tau_theta, tau_psi]``, computed from the rotor geometry in the vehicle config
(:func:`allocation_matrix`), never typed by hand.

Everything below the config layer is plain arrays and numba kernels: ``params`` is
``[m, g, Jxx, Jyy, Jzz]``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from companion.core.jit import kernel

from companion.base.config import VehicleConfig

# The state and measurement layout (paper eq. 1 and 3), shared with sim-bridge through the base.
from companion.base.layout import (ATT_IDX, MEAS_IDX, MEAS_NAMES, NX, NY, PHI, PHID, POS_IDX, PSI,  # noqa: F401
                                   PSID, PX, PY, PZ, RATE_IDX, STATE_NAMES, THETA, THETAD, TRACK_IDX, VEL_IDX,
                                   VX, VY, VZ, Y_ATT, Y_POS, Y_RATE)


def measurement_matrix() -> np.ndarray:
    """C of paper eq. (3): 9 x 12."""
    C = np.zeros((NY, NX))
    C[np.arange(NY), MEAS_IDX] = 1.0
    return C


def allocation_matrix(vehicle: VehicleConfig) -> np.ndarray:
    """Map rotor thrusts to [T, tau_phi, tau_theta, tau_psi] in the core (FLU) body frame.

    Geometry comes in PX4's FRD convention (x forward, y right). A rotor at body position
    (x, y_flu) pushing up with force F gives torque r x F = (y_flu F, -x F, 0). Its drag torque
    is opposite its spin: a counter-clockwise rotor (seen from above) yaws the body clockwise,
    i.e. negative about z-up: tau_psi = -b F for CCW, +b F for CW.
    """
    L, b = vehicle.arm_length_m, vehicle.drag_coefficient_m
    n = vehicle.n_motors
    A = np.zeros((4, n))
    for i, r in enumerate(vehicle.rotors):
        x_fwd, y_flu = r.x * L, -r.y * L
        A[0, i] = 1.0
        A[1, i] = y_flu
        A[2, i] = -x_fwd
        A[3, i] = -b if r.spin == "ccw" else b
    return A


@dataclass(frozen=True)
class Model:
    """What the controller and estimator believe about the vehicle (arrays only)."""

    params: np.ndarray  # [m, g, Jxx, Jyy, Jzz]
    A: np.ndarray  # 4 x n allocation
    dt: float
    u_min: float
    u_max: float

    @property
    def n_motors(self) -> int:
        return self.A.shape[1]

    @property
    def mass(self) -> float:
        return float(self.params[0])

    @property
    def weight(self) -> float:
        return float(self.params[0] * self.params[1])

    @classmethod
    def from_config(cls, vehicle: VehicleConfig) -> "Model":
        p = np.array([vehicle.mass_kg, vehicle.gravity_mps2, vehicle.inertia.jxx_kgm2,
                      vehicle.inertia.jyy_kgm2, vehicle.inertia.jzz_kgm2, vehicle.linear_drag_n_per_mps])
        return cls(p, allocation_matrix(vehicle), vehicle.dt_s, vehicle.thrust_min_n, vehicle.thrust_max_n)

    def hover_thrust(self, theta: np.ndarray | None = None) -> np.ndarray:
        """Per-motor command giving every motor the effective thrust m g / n (zero net torque).

        With a fault estimate, each command is raised by 1 / (1 - theta_i); clipped to bounds.
        This is the controller's safe fallback.
        """
        n = self.n_motors
        eff = np.full(n, self.weight / n)
        if theta is not None:
            th = np.clip(np.nan_to_num(np.asarray(theta, float), nan=0.0), 0.0, 0.95)
            eff = eff / (1.0 - th)
        return np.clip(eff, self.u_min, self.u_max)

    def opposite_pairs(self, tol: float = 1e-6) -> tuple[tuple[int, int], ...]:
        """The rotors (0-based) that sit on opposite arms and spin opposite ways: each pair's roll,
        pitch and yaw columns cancel, so losing both moves no torque at equal thrusts, only thrust
        (PX4 Hexa X: 1+2, 3+4, 5+6). Empty for a vehicle without such pairs (a quad X's opposite
        rotors spin the same way)."""
        G = self.A[1:4]
        scale = max(float(np.abs(G).max()), 1e-12)
        out = []
        for i in range(self.n_motors):
            for j in range(i + 1, self.n_motors):
                if np.abs(G[:, i] + G[:, j]).max() <= tol * scale:
                    out.append((i, j))
        return tuple(out)

    def hover_allocation(self, theta: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """Commands within the thrust bounds whose effective wrench (with the fault theta) comes
        closest to hovering, [m g, 0, 0, 0], and the distance left [N, N m]: 0 while the vehicle
        can still hover, > 0 when the faults have taken it past what it can fly (a non-finite
        theta counts as healthy).

        Bounded least squares by clamping: the minimum-norm solution over the free motors, the motor
        furthest out of its bounds fixed at the bound, repeated (at most n times). Exact whenever
        the minimum-norm command is within the bounds (every healthy or single-motor case here),
        otherwise it can only overstate the distance. (scipy's bounded least squares costs the
        live companion 21 MB of resident memory to import, for one alert.)"""
        return self.allocation(np.array([self.weight, 0.0, 0.0, 0.0]), theta)

    def allocation(self, wrench, theta: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """Commands within the thrust bounds whose effective wrench (with the fault theta) comes
        closest to ``wrench`` [thrust N, roll, pitch, yaw torque N m], and the distance left, by
        the bounded least squares of :meth:`hover_allocation`."""
        th = np.zeros(self.n_motors) if theta is None else np.clip(np.nan_to_num(np.asarray(theta, float)), 0.0, 1.0)
        Ae = self.A * (1.0 - th)
        w = np.asarray(wrench, float)
        u = np.zeros(self.n_motors)
        free = np.ones(self.n_motors, bool)
        for _ in range(self.n_motors):
            rest = w - Ae[:, ~free] @ u[~free]
            u[free] = np.linalg.lstsq(Ae[:, free], rest, rcond=None)[0]
            out = np.maximum(u - self.u_max, self.u_min - u) * free
            if out.max() <= 1e-12:
                break
            k = int(np.argmax(out))
            u[k] = self.u_max if u[k] > self.u_max else self.u_min
            free[k] = False
            if not free.any():
                break
        u = np.clip(u, self.u_min, self.u_max)
        return u, float(np.linalg.norm(Ae @ u - w))

    def f(self, x: np.ndarray, u: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """Continuous dynamics dX/dt."""
        th = np.zeros(self.n_motors) if theta is None else theta
        out = np.empty(NX)
        deriv(x, self.A @ ((1.0 - th) * u), self.params, out)
        return out

    def step(self, x: np.ndarray, u: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """Discrete model X_{k+1} = f_d(X_k, u_k, theta_k) (forward Euler at dt)."""
        th = np.zeros(self.n_motors) if theta is None else theta
        out = np.empty(NX)
        euler_step(x, self.A @ ((1.0 - th) * u), self.params, self.dt, out)
        return out

    def jacobians(self, x: np.ndarray, u: np.ndarray, theta: np.ndarray | None = None):
        """Discrete Jacobians (F = d f_d / dX, B = d f_d / du, E = d f_d / d theta)."""
        th = np.zeros(self.n_motors) if theta is None else theta
        Fd = np.empty((NX, NX))
        Bd = np.empty((NX, self.n_motors))
        Ed = np.empty((NX, self.n_motors))
        discrete_jacobians(x, u, th, self.A, self.params, self.dt, Fd, Bd, Ed)
        return Fd, Bd, Ed


# ----------------------------------------------------------------------------- kernels
@kernel
def trig(x, out):
    """[sin phi, cos phi, sin theta, cos theta, sin psi, cos psi] of state x."""
    out[0] = np.sin(x[PHI])
    out[1] = np.cos(x[PHI])
    out[2] = np.sin(x[THETA])
    out[3] = np.cos(x[THETA])
    out[4] = np.sin(x[PSI])
    out[5] = np.cos(x[PSI])


@kernel
def dyn_consts(p):
    """Constants of the equations of motion from p = [m, g, Jxx, Jyy, Jzz(, kv)]:
    (1/m, g, 1/Jxx, 1/Jyy, 1/Jzz, (Jyy-Jzz)/Jxx, (Jzz-Jxx)/Jyy, (Jxx-Jyy)/Jzz, kv/m), kv the linear
    drag [N per m/s] (0 when p has five entries). Computed once per rollout so the per-step
    kernels multiply instead of divide."""
    m, g, jxx, jyy, jzz = p[0], p[1], p[2], p[3], p[4]
    kd = p[5] / m if p.shape[0] > 5 else 0.0
    # p[6:9] (optional): an external acceleration [m/s^2] in the world frame (z up), the
    # estimator's disturbance (wind, drag, a mass the model does not know); constant in the state,
    # so no Jacobian or adjoint changes
    dx, dy, dz = (p[6], p[7], p[8]) if p.shape[0] > 8 else (0.0, 0.0, 0.0)
    return (1.0 / m, g, 1.0 / jxx, 1.0 / jyy, 1.0 / jzz, (jyy - jzz) / jxx, (jzz - jxx) / jyy,
            (jxx - jyy) / jzz, kd, dx, dy, dz)


@kernel
def ang_acc(phid, thd, psid, tau_phi, tau_th, tau_psi, c):
    """(phi'', theta'', psi'') of eq. (1): Euler's equations with the body torques; c = dyn_consts."""
    return (c[5] * thd * psid + tau_phi * c[2],
            c[6] * phid * psid + tau_th * c[3],
            c[7] * phid * thd + tau_psi * c[4])


@kernel
def lin_acc(sphi, cphi, sth, cth, spsi, cpsi, T, c):
    """(x'', y'', z'') of eq. (1) (z up) for the total thrust T; c = dyn_consts."""
    tm = T * c[0]
    return ((cphi * sth * cpsi + sphi * spsi) * tm,
            (cphi * sth * spsi - sphi * cpsi) * tm,
            cphi * cth * tm - c[1])


@kernel
def lin_acc_drag(sphi, cphi, sth, cth, spsi, cpsi, T, vx, vy, vz, c):
    """:func:`lin_acc` with the linear drag -kv v / m of velocity (vx, vy, vz) (c[8] = kv / m) and
    the external acceleration c[9:12]."""
    ax, ay, az = lin_acc(sphi, cphi, sth, cth, spsi, cpsi, T, c)
    return ax - c[8] * vx + c[9], ay - c[8] * vy + c[10], az - c[8] * vz + c[11]


@kernel
def deriv_t(x, w, p, tr, out):
    """dX/dt for the body wrench w = [T, tau_phi, tau_theta, tau_psi], trig of x given."""
    c = dyn_consts(p)
    out[PHI] = x[PHID]
    out[THETA] = x[THETAD]
    out[PSI] = x[PSID]
    out[PHID], out[THETAD], out[PSID] = ang_acc(x[PHID], x[THETAD], x[PSID], w[1], w[2], w[3], c)
    out[PX] = x[VX]
    out[PY] = x[VY]
    out[PZ] = x[VZ]
    out[VX], out[VY], out[VZ] = lin_acc_drag(tr[0], tr[1], tr[2], tr[3], tr[4], tr[5], w[0], x[VX], x[VY], x[VZ], c)


@kernel
def deriv(x, w, p, out):
    """dX/dt for the body wrench w = [T, tau_phi, tau_theta, tau_psi]."""
    tr = np.empty(6)
    trig(x, tr)
    deriv_t(x, w, p, tr, out)


@kernel
def euler_step(x, w, p, dt, out):
    d = np.empty(NX)
    deriv(x, w, p, d)
    for i in range(NX):
        out[i] = x[i] + dt * d[i]


@kernel
def jac_x(x, w, p, J):
    """J = d deriv / dX (12 x 12)."""
    m, jxx, jyy, jzz = p[0], p[2], p[3], p[4]
    T = w[0]
    sphi, cphi = np.sin(x[PHI]), np.cos(x[PHI])
    sth, cth = np.sin(x[THETA]), np.cos(x[THETA])
    spsi, cpsi = np.sin(x[PSI]), np.cos(x[PSI])
    a1 = (jyy - jzz) / jxx
    a2 = (jzz - jxx) / jyy
    a3 = (jxx - jyy) / jzz
    J[:, :] = 0.0
    J[PHI, PHID] = 1.0
    J[PHID, THETAD] = a1 * x[PSID]
    J[PHID, PSID] = a1 * x[THETAD]
    J[THETA, THETAD] = 1.0
    J[THETAD, PHID] = a2 * x[PSID]
    J[THETAD, PSID] = a2 * x[PHID]
    J[PSI, PSID] = 1.0
    J[PSID, PHID] = a3 * x[THETAD]
    J[PSID, THETAD] = a3 * x[PHID]
    J[PX, VX] = 1.0
    tm = T / m
    J[VX, PHI] = (-sphi * sth * cpsi + cphi * spsi) * tm
    J[VX, THETA] = cphi * cth * cpsi * tm
    J[VX, PSI] = (-cphi * sth * spsi + sphi * cpsi) * tm
    J[PY, VY] = 1.0
    J[VY, PHI] = (-sphi * sth * spsi - cphi * cpsi) * tm
    J[VY, THETA] = cphi * cth * spsi * tm
    J[VY, PSI] = (cphi * sth * cpsi + sphi * spsi) * tm
    J[PZ, VZ] = 1.0
    J[VZ, PHI] = -sphi * cth * tm
    J[VZ, THETA] = -cphi * sth * tm
    if p.shape[0] > 5:  # linear drag
        J[VX, VX] = J[VY, VY] = J[VZ, VZ] = -p[5] / m


@kernel
def jac_w(x, p, J):
    """J = d deriv / dw (12 x 4), w = [T, tau_phi, tau_theta, tau_psi]."""
    m, jxx, jyy, jzz = p[0], p[2], p[3], p[4]
    sphi, cphi = np.sin(x[PHI]), np.cos(x[PHI])
    sth, cth = np.sin(x[THETA]), np.cos(x[THETA])
    spsi, cpsi = np.sin(x[PSI]), np.cos(x[PSI])
    J[:, :] = 0.0
    J[PHID, 1] = 1.0 / jxx
    J[THETAD, 2] = 1.0 / jyy
    J[PSID, 3] = 1.0 / jzz
    J[VX, 0] = (cphi * sth * cpsi + sphi * spsi) / m
    J[VY, 0] = (cphi * sth * spsi - sphi * cpsi) / m
    J[VZ, 0] = cphi * cth / m


@kernel
def vjp_c(x, T, c, tr, lam, gx, gw):
    """Vector-Jacobian products: gx = (d deriv/dX)^T lam, gw = (d deriv/dw)^T lam, for the thrust T
    of w, c = dyn_consts and tr = trig of x.

    Written out term by term (the Jacobians are sparse) for the NMPC adjoint.
    """
    im, ijxx, ijyy, ijzz, a1, a2, a3 = c[0], c[2], c[3], c[4], c[5], c[6], c[7]
    sphi, cphi, sth, cth, spsi, cpsi = tr[0], tr[1], tr[2], tr[3], tr[4], tr[5]
    tm = T * im
    r7 = cphi * sth * cpsi + sphi * spsi
    r9 = cphi * sth * spsi - sphi * cpsi
    r11 = cphi * cth
    l7, l9, l11 = lam[VX], lam[VY], lam[VZ]
    gx[PHI] = tm * (l7 * (-sphi * sth * cpsi + cphi * spsi) + l9 * (-sphi * sth * spsi - cphi * cpsi)
                  - l11 * sphi * cth)
    gx[PHID] = lam[PHI] + lam[THETAD] * a2 * x[PSID] + lam[PSID] * a3 * x[THETAD]
    gx[THETA] = tm * (l7 * cphi * cth * cpsi + l9 * cphi * cth * spsi - l11 * cphi * sth)
    gx[THETAD] = lam[PHID] * a1 * x[PSID] + lam[THETA] + lam[PSID] * a3 * x[PHID]
    gx[PSI] = tm * (l7 * (-cphi * sth * spsi + sphi * cpsi) + l9 * r7)
    gx[PSID] = lam[PHID] * a1 * x[THETAD] + lam[THETAD] * a2 * x[PHID] + lam[PSI]
    gx[PX] = 0.0
    gx[VX] = lam[PX] - c[8] * l7
    gx[PY] = 0.0
    gx[VY] = lam[PY] - c[8] * l9
    gx[PZ] = 0.0
    gx[VZ] = lam[PZ] - c[8] * l11
    gw[0] = (l7 * r7 + l9 * r9 + l11 * r11) * im
    gw[1] = lam[PHID] * ijxx
    gw[2] = lam[THETAD] * ijyy
    gw[3] = lam[PSID] * ijzz


@kernel
def vjp_t(x, w, p, tr, lam, gx, gw):
    """:func:`vjp_c` for the wrench w and parameters p."""
    vjp_c(x, w[0], dyn_consts(p), tr, lam, gx, gw)


@kernel
def vjp(x, w, p, lam, gx, gw):
    """:func:`vjp_t` computing the trig of x itself."""
    tr = np.empty(6)
    trig(x, tr)
    vjp_t(x, w, p, tr, lam, gx, gw)


@kernel
def discrete_jacobians(x, u, theta, A, p, dt, Fd, Bd, Ed):
    """Jacobians of the Euler step: Fd = I + dt Jx, Bd = dt Jw A diag(1-theta), Ed = -dt Jw A diag(u)."""
    n = u.shape[0]
    ueff = (1.0 - theta) * u
    w = A @ ueff
    Jx = np.empty((NX, NX))
    jac_x(x, w, p, Jx)
    Jw = np.empty((NX, 4))
    jac_w(x, p, Jw)
    JwA = Jw @ A
    for i in range(NX):
        for j in range(NX):
            Fd[i, j] = dt * Jx[i, j]
        Fd[i, i] += 1.0
        for j in range(n):
            Bd[i, j] = dt * JwA[i, j] * (1.0 - theta[j])
            Ed[i, j] = -dt * JwA[i, j] * u[j]


@kernel
def rk4_substeps(x, w, p, h, n, out):
    """n classical RK4 steps of size h with the wrench w held (the plant's integrator)."""
    y = x.copy()
    k1 = np.empty(NX)
    k2 = np.empty(NX)
    k3 = np.empty(NX)
    k4 = np.empty(NX)
    tmp = np.empty(NX)
    for _ in range(n):
        deriv(y, w, p, k1)
        for i in range(NX):
            tmp[i] = y[i] + 0.5 * h * k1[i]
        deriv(tmp, w, p, k2)
        for i in range(NX):
            tmp[i] = y[i] + 0.5 * h * k2[i]
        deriv(tmp, w, p, k3)
        for i in range(NX):
            tmp[i] = y[i] + h * k3[i]
        deriv(tmp, w, p, k4)
        for i in range(NX):
            y[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    out[:] = y
