"""Rotor-level rigid-body dynamics in PX4's frames (world NED, body FRD), as numba kernels.

State ``s`` (13 + n)::

    [pN pE pD | vN vE vD | qw qx qy qz | p q r | w_1 .. w_n]

position and velocity in NED, the unit quaternion of the body FRD frame in NED (Hamilton,
scalar first; ``R(q)`` maps FRD vectors to NED), body rates in FRD, rotor speeds [rad/s].

Per rotor i (hub position r_i and unit thrust axis a_i in FRD, spin sign s_i = +1 for a rotor
turning counter-clockwise seen from above, i.e. spin vector along a_i, -1 for clockwise):

    v_i   = R^T (v - v_wind) + omega x r_i            airspeed at the hub, FRD
    f_i   = k_T w_i^2 a_i - k_d w_i (v_i - (v_i.a_i) a_i) - k_z w_i (v_i.a_i) a_i
    tau_i = r_i x f_i - s_i k_Q w_i^2 a_i             (drag torque opposes the spin)

Body drag at the centre of mass (airspeed v_b = R^T (v - v_wind)):
``-c_lin * v_b - c_quad * |v_b| * v_b`` (per body axis). Then Newton-Euler::

    p' = v,   v' = R F / m + g e_D,   q' = q (x) [0, omega] / 2,
    J omega' = tau - omega x J omega,   w_i' = (w_sp,i - w_i) / T_m    (T_m = 0: w_i = w_sp,i)

Integrated by classical RK4 with the setpoint, wind and coefficients held over a step;
the quaternion is normalised after every sub-step; ground contact follows each sub-step.

Ground contact stops a descent through the landing gear at ``GEAR_DECEL`` (not in one sub-step),
and a step that touched the ground reports its mean specific force, the velocity change over the
step less gravity: an accelerometer sees the touchdown's deceleration, so an autopilot's estimator
integrating it (PX4's EKF2) stops where the vehicle stops. (Reporting only the resting -g after an
instantaneous stop hid the landing's 0.5-0.6 m/s from the IMU: EKF2 then believed the vehicle was
still sinking, up to 1.2 m/s, and its height ran 0.5-1.3 m below the ground after touchdown.)
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# rows of the per-rotor geometry array ``geo`` (n x 7)
G_POS, G_AXIS, G_SPIN = 0, 3, 6
# columns of the per-rotor coefficient array ``coef`` (n x 5)
C_KT, C_KQ, C_KD, C_KZ, C_TAU = 0, 1, 2, 3, 4
# entries of the body array ``body``: m, g, J (9, row-major), J^-1 (9), c_lin (3), c_quad (3)
B_M, B_G, B_J, B_JINV, B_LIN, B_QUAD, B_LEN = 0, 1, 2, 11, 20, 23, 26
NS_BASE = 13
# the landing gear's stopping deceleration on touchdown [m/s^2]: skids or legs that give a few
# centimetres (1 m/s stops in 33 ms over 17 mm), well inside an IMU's 16 g range
GEAR_DECEL = 30.0


@njit(cache=True)
def rotation(q0, q1, q2, q3, R):
    """R(q): FRD -> NED, for a quaternion of any norm (normalised here)."""
    n2 = q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3
    s = 2.0 / n2
    R[0, 0] = 1.0 - s * (q2 * q2 + q3 * q3)
    R[0, 1] = s * (q1 * q2 - q0 * q3)
    R[0, 2] = s * (q1 * q3 + q0 * q2)
    R[1, 0] = s * (q1 * q2 + q0 * q3)
    R[1, 1] = 1.0 - s * (q1 * q1 + q3 * q3)
    R[1, 2] = s * (q2 * q3 - q0 * q1)
    R[2, 0] = s * (q1 * q3 - q0 * q2)
    R[2, 1] = s * (q2 * q3 + q0 * q1)
    R[2, 2] = 1.0 - s * (q1 * q1 + q2 * q2)


@njit(cache=True)
def wrench(s, geo, coef, body, wind, R, F, M):
    """Body force F and moment M (FRD) of rotors and drag at state s; R = R(q) filled in too."""
    n = geo.shape[0]
    rotation(s[6], s[7], s[8], s[9], R)
    van, vae, vad = s[3] - wind[0], s[4] - wind[1], s[5] - wind[2]
    vb0 = R[0, 0] * van + R[1, 0] * vae + R[2, 0] * vad
    vb1 = R[0, 1] * van + R[1, 1] * vae + R[2, 1] * vad
    vb2 = R[0, 2] * van + R[1, 2] * vae + R[2, 2] * vad
    wx, wy, wz = s[10], s[11], s[12]
    sp = math.sqrt(vb0 * vb0 + vb1 * vb1 + vb2 * vb2)
    F[0] = -body[B_LIN] * vb0 - body[B_QUAD] * sp * vb0
    F[1] = -body[B_LIN + 1] * vb1 - body[B_QUAD + 1] * sp * vb1
    F[2] = -body[B_LIN + 2] * vb2 - body[B_QUAD + 2] * sp * vb2
    M[0] = 0.0
    M[1] = 0.0
    M[2] = 0.0
    for i in range(n):
        w = s[NS_BASE + i]
        rx, ry, rz = geo[i, 0], geo[i, 1], geo[i, 2]
        ax, ay, az = geo[i, 3], geo[i, 4], geo[i, 5]
        # hub airspeed: v_b + omega x r
        lx = vb0 + wy * rz - wz * ry
        ly = vb1 + wz * rx - wx * rz
        lz = vb2 + wx * ry - wy * rx
        va = lx * ax + ly * ay + lz * az
        ix, iy, iz = lx - va * ax, ly - va * ay, lz - va * az
        T = coef[i, C_KT] * w * w
        kd = coef[i, C_KD] * w
        kz = coef[i, C_KZ] * w * va
        fx = T * ax - kd * ix - kz * ax
        fy = T * ay - kd * iy - kz * ay
        fz = T * az - kd * iz - kz * az
        F[0] += fx
        F[1] += fy
        F[2] += fz
        q = -geo[i, G_SPIN] * coef[i, C_KQ] * w * w
        M[0] += ry * fz - rz * fy + q * ax
        M[1] += rz * fx - rx * fz + q * ay
        M[2] += rx * fy - ry * fx + q * az


@njit(cache=True)
def deriv(s, wsp, geo, coef, body, wind, out):
    """ds/dt at state s for rotor-speed setpoints wsp (already within the speed limits)."""
    R = np.empty((3, 3))
    F = np.empty(3)
    M = np.empty(3)
    wrench(s, geo, coef, body, wind, R, F, M)
    im = 1.0 / body[B_M]
    out[0] = s[3]
    out[1] = s[4]
    out[2] = s[5]
    out[3] = (R[0, 0] * F[0] + R[0, 1] * F[1] + R[0, 2] * F[2]) * im
    out[4] = (R[1, 0] * F[0] + R[1, 1] * F[1] + R[1, 2] * F[2]) * im
    out[5] = (R[2, 0] * F[0] + R[2, 1] * F[1] + R[2, 2] * F[2]) * im + body[B_G]
    q0, q1, q2, q3 = s[6], s[7], s[8], s[9]
    p, q, r = s[10], s[11], s[12]
    out[6] = 0.5 * (-q1 * p - q2 * q - q3 * r)
    out[7] = 0.5 * (q0 * p + q2 * r - q3 * q)
    out[8] = 0.5 * (q0 * q - q1 * r + q3 * p)
    out[9] = 0.5 * (q0 * r + q1 * q - q2 * p)
    J = body[B_J:B_J + 9]
    Ji = body[B_JINV:B_JINV + 9]
    hx = J[0] * p + J[1] * q + J[2] * r
    hy = J[3] * p + J[4] * q + J[5] * r
    hz = J[6] * p + J[7] * q + J[8] * r
    tx = M[0] - (q * hz - r * hy)
    ty = M[1] - (r * hx - p * hz)
    tz = M[2] - (p * hy - q * hx)
    out[10] = Ji[0] * tx + Ji[1] * ty + Ji[2] * tz
    out[11] = Ji[3] * tx + Ji[4] * ty + Ji[5] * tz
    out[12] = Ji[6] * tx + Ji[7] * ty + Ji[8] * tz
    for i in range(geo.shape[0]):
        tau = coef[i, C_TAU]
        out[NS_BASE + i] = 0.0 if tau <= 0.0 else (wsp[i] - s[NS_BASE + i]) / tau


@njit(cache=True)
def _ground(s, geo, coef, body, mu, h):
    """Ground plane at pD = 0: no sinking, Coulomb friction on the horizontal speed, and a vehicle
    whose rotors cannot lift it rests level (yaw kept, rates zeroed). Returns True on the ground."""
    if s[2] < 0.0:
        return False
    s[2] = 0.0
    if s[5] > 0.0:
        s[5] = max(s[5] - GEAR_DECEL * h, 0.0)
    g = body[B_G]
    v = math.sqrt(s[3] * s[3] + s[4] * s[4])
    if v > 0.0:
        k = max(v - mu * g * h, 0.0) / v
        s[3] *= k
        s[4] *= k
    lift = 0.0
    for i in range(geo.shape[0]):
        w = s[NS_BASE + i]
        lift -= coef[i, C_KT] * w * w * geo[i, 5]
    if lift < body[B_M] * g:
        q0, q1, q2, q3 = s[6], s[7], s[8], s[9]
        yaw = math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
        s[6] = math.cos(0.5 * yaw)
        s[7] = 0.0
        s[8] = 0.0
        s[9] = math.sin(0.5 * yaw)
        s[10] = 0.0
        s[11] = 0.0
        s[12] = 0.0
    return True


@njit(cache=True)
def advance(s, wsp, geo, coef, body, wind, h, nsub, ground, mu, sf):
    """``nsub`` RK4 sub-steps of size h with wsp, coefficients and wind held; s updated in place.

    ``sf`` receives the specific force (FRD, m/s^2) at the end: what an accelerometer measures,
    (F_rotors + F_drag) / m in flight; for a step that touched the ground, the step's mean,
    R^T (dv / dt - g e_D) (-R^T g e_D resting). Returns True if the vehicle ends on the ground
    (only when ``ground``)."""
    ns = s.shape[0]
    k1 = np.empty(ns)
    k2 = np.empty(ns)
    k3 = np.empty(ns)
    k4 = np.empty(ns)
    tmp = np.empty(ns)
    n = geo.shape[0]
    on = False
    touched = False
    v0N, v0E, v0D = s[3], s[4], s[5]
    for _ in range(nsub):
        for i in range(n):
            if coef[i, C_TAU] <= 0.0:
                s[NS_BASE + i] = wsp[i]
        deriv(s, wsp, geo, coef, body, wind, k1)
        for j in range(ns):
            tmp[j] = s[j] + 0.5 * h * k1[j]
        deriv(tmp, wsp, geo, coef, body, wind, k2)
        for j in range(ns):
            tmp[j] = s[j] + 0.5 * h * k2[j]
        deriv(tmp, wsp, geo, coef, body, wind, k3)
        for j in range(ns):
            tmp[j] = s[j] + h * k3[j]
        deriv(tmp, wsp, geo, coef, body, wind, k4)
        for j in range(ns):
            s[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
        qn = math.sqrt(s[6] * s[6] + s[7] * s[7] + s[8] * s[8] + s[9] * s[9])
        for j in range(6, 10):
            s[j] /= qn
        on = _ground(s, geo, coef, body, mu, h) if ground else False
        touched = touched or on
    R = np.empty((3, 3))
    F = np.empty(3)
    M = np.empty(3)
    wrench(s, geo, coef, body, wind, R, F, M)
    if touched:
        dt = nsub * h
        aN = (s[3] - v0N) / dt
        aE = (s[4] - v0E) / dt
        aD = (s[5] - v0D) / dt - body[B_G]
        for j in range(3):
            sf[j] = R[0, j] * aN + R[1, j] * aE + R[2, j] * aD
    else:
        im = 1.0 / body[B_M]
        for j in range(3):
            sf[j] = F[j] * im
    return on


@njit(cache=True)
def quat_to_euler(q0, q1, q2, q3):
    """ZYX roll, pitch, yaw of a unit quaternion (FRD in NED)."""
    roll = math.atan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
    sp = 2.0 * (q0 * q2 - q3 * q1)
    sp = min(1.0, max(-1.0, sp))
    pitch = math.asin(sp)
    yaw = math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
    return roll, pitch, yaw


def euler_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """[w, x, y, z] of the ZYX rotation roll, pitch, yaw."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


@njit(cache=True)
def esc_setpoints(c, w_min, w_max, k, scale, w_cap, out):
    """Rotor-speed setpoints of normalised commands c (clipped to [0, 1]): PX4's thrust model
    inverted into speed, scaled by the battery, then held within [w_min, w_cap_i]."""
    a = w_max * w_max - w_min * w_min
    for i in range(c.shape[0]):
        ci = min(1.0, max(0.0, c[i]))
        w = math.sqrt(w_min * w_min + a * ((1.0 - k) * ci + k * ci * ci)) * scale
        out[i] = min(max(w, w_min), w_cap[i])


@njit(cache=True)
def shaft_power(s, coef):
    """Sum of k_Q |w|^3 over the rotors [W]."""
    p = 0.0
    for i in range(coef.shape[0]):
        w = abs(s[NS_BASE + i])
        p += coef[i, C_KQ] * w * w * w
    return p
