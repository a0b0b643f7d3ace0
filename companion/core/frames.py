"""All frame and rate conversions between PX4/MAVLink (NED world, FRD body) and the core.

The core uses the paper's z-up frame: world NWU (x north, y west, z up), body FLU (x forward,
y left, z up), Euler angles ZYX. Both pairs differ from PX4's by a rotation of pi about x, so

    R_core = Rx(pi) R_ned Rx(pi)  =>  phi = roll, theta = -pitch, psi = -yaw,
    position (x, y, z) = (north, -east, -down), velocities likewise,
    FLU body rates (p, -q, -r) from FRD body rates (p, q, r).

MAVLink's ATTITUDE carries body rates, the paper's state holds Euler-angle rates: the ZYX
kinematics below convert (singular at theta = +-90 deg, where the vehicle is lost anyway; the
functions clamp cos(theta) away from zero so they never return inf).
"""
from __future__ import annotations

import math

import numpy as np

_COS_MIN = 1e-6


def ned_to_core_xyz(x: float, y: float, z: float) -> tuple[float, float, float]:
    """One NED vector's components to the core's NWU (z up), in plain floats: no arrays made, for
    what runs on every telemetry sample."""
    return x, -y, -z


def ned_to_core(v_ned) -> np.ndarray:
    """A position or velocity in NED to the core's NWU (z up). Its own inverse."""
    v = np.asarray(v_ned, dtype=float)
    return np.array([v[..., 0], -v[..., 1], -v[..., 2]]).T if v.ndim > 1 else np.array(ned_to_core_xyz(*v[:3]))


core_to_ned = ned_to_core


def frd_euler_to_core(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """PX4 roll, pitch, yaw (FRD body relative to NED) to the core's phi, theta, psi."""
    return roll, -pitch, -yaw


core_euler_to_frd = frd_euler_to_core  # its own inverse


def body_to_euler_rates(phi: float, theta: float, p: float, q: float, r: float):
    """ZYX Euler-angle rates from body rates (both in the same frame pair)."""
    s, c = math.sin(phi), math.cos(phi)
    ct = math.cos(theta)
    if abs(ct) < _COS_MIN:
        ct = math.copysign(_COS_MIN, ct)
    tt = math.sin(theta) / ct
    phid = p + (q * s + r * c) * tt
    thetad = q * c - r * s
    psid = (q * s + r * c) / ct
    return phid, thetad, psid


def euler_to_body_rates(phi: float, theta: float, phid: float, thetad: float, psid: float):
    """Body rates from ZYX Euler-angle rates: the inverse of :func:`body_to_euler_rates`."""
    s, c = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    p = phid - psid * st
    q = thetad * c + psid * s * ct
    r = -thetad * s + psid * c * ct
    return p, q, r


def measurement_from_px4(roll, pitch, yaw, p_frd, q_frd, r_frd, pos_ned) -> np.ndarray:
    """The paper's measurement Y (9) from ATTITUDE (FRD/NED) and LOCAL_POSITION_NED."""
    phi, theta, psi = frd_euler_to_core(roll, pitch, yaw)
    phid, thetad, psid = body_to_euler_rates(phi, theta, p_frd, -q_frd, -r_frd)
    x, y, z = ned_to_core(pos_ned)
    return np.array([phi, phid, theta, thetad, psi, psid, x, y, z])


def px4_from_state(X) -> dict:
    """What a PX4 autopilot would report for core state X: attitude (FRD/NED), body rates (FRD),
    position and velocity (NED)."""
    phi, phid, theta, thetad, psi, psid = X[0], X[1], X[2], X[3], X[4], X[5]
    p, q, r = euler_to_body_rates(phi, theta, phid, thetad, psid)
    roll, pitch, yaw = core_euler_to_frd(phi, theta, psi)
    return {
        "roll": roll, "pitch": pitch, "yaw": wrap_pi(yaw),
        "rollspeed": p, "pitchspeed": -q, "yawspeed": -r,
        "pos_ned": core_to_ned([X[6], X[8], X[10]]),
        "vel_ned": core_to_ned([X[7], X[9], X[11]]),
    }


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """[w, x, y, z] of the ZYX rotation (MAVLink's ATTITUDE_QUATERNION convention)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def quaternion_to_euler(q) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def unwrap_to(a: float, ref: float) -> float:
    """The angle a + 2 pi k closest to ref (keeps yaw continuous for the filter)."""
    return ref + wrap_pi(a - ref)
