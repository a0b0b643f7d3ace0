"""MAVLink telemetry built from the plant, in PX4's frames and units (no I/O).

Attitude, body rates and position come from the plant's *measurement* (``Plant.measure()``), so
the scenario's sensor faults appear on the wire; a NaN (dropout) in any channel a message needs
means the message is not sent this time. Velocities come from the plant's velocity sensor where
it has one (the rotor-level plants: its noise, bias and delay), from the true state otherwise (the
paper's plant measures none). Local NED origin = home; global position by a flat-earth offset from home.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.base.layout import VX, VY, VZ, Y_ATT, Y_POS, Y_RATE
from companion.core.frames import euler_to_body_rates, euler_to_quaternion, wrap_pi

EARTH_R = 6378137.0

# SYS_STATUS sensor bits, all present, enabled and healthy unless a dropout says otherwise.
S = mavlink
_GYRO_BITS = S.MAV_SYS_STATUS_SENSOR_3D_GYRO
_ATT_BITS = (S.MAV_SYS_STATUS_SENSOR_3D_ACCEL | S.MAV_SYS_STATUS_SENSOR_3D_MAG | S.MAV_SYS_STATUS_AHRS
             | S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION)
_POS_BITS = (S.MAV_SYS_STATUS_SENSOR_GPS | S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
             | S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
             | S.MAV_SYS_STATUS_SENSOR_YAW_POSITION)
_OTHER_BITS = S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | S.MAV_SYS_STATUS_SENSOR_BATTERY
PREARM_BIT = S.MAV_SYS_STATUS_PREARM_CHECK
ALL_SENSOR_BITS = _GYRO_BITS | _ATT_BITS | _POS_BITS | _OTHER_BITS | PREARM_BIT

# HIGHRES_IMU fields_updated: every field, accelerometer to temperature
IMU_ALL_FIELDS = sum(v for v in S.enums["HIGHRES_IMU_UPDATED_FLAGS"] if v > 0 and v & (v - 1) == 0)  # the single bits
PX4_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # v1.14.0 official
CAPABILITIES = (S.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | S.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | S.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | S.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)


@dataclass(frozen=True)
class Home:
    lat_deg: float = 47.397742  # PX4 SITL's default home (Zurich)
    lon_deg: float = 8.545594
    alt_m: float = 488.0


@dataclass
class Snapshot:
    """What the telemetry of one instant is built from."""

    now_us: int
    X: np.ndarray  # true core-frame state
    y: np.ndarray  # measurement (9, may hold NaN)
    thrust_n: float  # total effective thrust
    on_ground: bool
    vel_ned: np.ndarray | None = None  # the plant's velocity sensor reading (NED), if it has one


def _rot_frd_to_ned(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    return np.array([[cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
                     [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
                     [-sp, sr * cp, cr * cp]])


class Measured:
    """PX4-frame quantities from one snapshot, computed once and shared by all messages."""

    def __init__(self, s: Snapshot, gravity: float, mass: float):
        y, X = s.y, s.X
        phi, theta, psi = y[Y_ATT]
        phid, thetad, psid = y[Y_RATE]
        self.att_ok = bool(np.all(np.isfinite(y[Y_ATT])) and np.all(np.isfinite(y[Y_RATE])))
        self.pos_ok = bool(np.all(np.isfinite(y[Y_POS])))
        # the body rates need roll and pitch and the three Euler rates, not the yaw
        self.gyro_ok = bool(np.all(np.isfinite([phi, theta, phid, thetad, psid])))
        if self.att_ok:
            p, q, r = euler_to_body_rates(phi, theta, phid, thetad, psid)
            self.roll, self.pitch, self.yaw = float(wrap_pi(phi)), float(wrap_pi(-theta)), float(wrap_pi(-psi))
            self.rates = (float(p), float(-q), float(-r))
            self.q = euler_to_quaternion(self.roll, self.pitch, self.yaw)
            self.R = _rot_frd_to_ned(self.roll, self.pitch, self.yaw)
        if self.pos_ok:
            n, w, u = y[Y_POS]  # z-up north, west, up -> NED
            self.pos = (float(n), float(-w), float(-u))
        if s.vel_ned is not None and np.all(np.isfinite(s.vel_ned)):
            self.vel = (float(s.vel_ned[0]), float(s.vel_ned[1]), float(s.vel_ned[2]))
        else:
            self.vel = (float(X[VX]), float(-X[VY]), float(-X[VZ]))
        # Specific force in FRD: thrust along -z in the air, the ground's reaction when on it.
        if self.att_ok:
            if s.on_ground:
                self.acc = tuple(float(v) for v in self.R.T @ np.array([0.0, 0.0, -gravity]))
            else:
                self.acc = (0.0, 0.0, float(-s.thrust_n / mass))


class TelemetryBuilder:
    """Builds one named stream message (or None when its sensor dropped out)."""

    def __init__(self, mav: mavlink.MAVLink, home: Home, gravity: float, mass: float):
        self.mav = mav
        self.home = home
        self.g, self.m = gravity, mass
        self._cos_lat = math.cos(math.radians(home.lat_deg))

    def measured(self, s: Snapshot) -> Measured:
        return Measured(s, self.g, self.m)

    def build(self, name: str, s: Snapshot, m: Measured, vehicle, prearm_ok: bool):
        t_ms = (s.now_us // 1000) & 0xFFFFFFFF
        mav = self.mav
        if getattr(vehicle, "booting", False) and name in ("ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT"):
            return None  # PX4 streams these only once its estimator has settled
        if name == "HEARTBEAT":
            return mav.heartbeat_encode(S.MAV_TYPE_HEXAROTOR, S.MAV_AUTOPILOT_PX4, vehicle.base_mode,
                                        vehicle.custom_mode, vehicle.system_status)
        if name == "ATTITUDE":
            if not m.att_ok:
                return None
            return mav.attitude_encode(t_ms, m.roll, m.pitch, m.yaw, *m.rates)
        if name == "ATTITUDE_QUATERNION":
            if not m.att_ok:
                return None
            return mav.attitude_quaternion_encode(t_ms, *[float(v) for v in m.q], *m.rates, [0.0, 0.0, 0.0, 0.0])
        if name == "LOCAL_POSITION_NED":
            if not m.pos_ok:
                return None
            return mav.local_position_ned_encode(t_ms, *m.pos, *m.vel)
        if name == "GLOBAL_POSITION_INT":
            if not m.pos_ok:
                return None
            n, e, d = m.pos
            lat = self.home.lat_deg + math.degrees(n / EARTH_R)
            lon = self.home.lon_deg + math.degrees(e / (EARTH_R * self._cos_lat))
            hdg = int(round(math.degrees(m.yaw) % 360 * 100)) % 36000 if m.att_ok else 65535
            return mav.global_position_int_encode(
                t_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((self.home.alt_m - d) * 1000)),
                int(round(-d * 1000)), *[int(round(max(-32767, min(32767, v * 100)))) for v in m.vel], hdg)
        if name == "ODOMETRY":
            if not (m.att_ok and m.pos_ok):
                return None
            nan21 = [float("nan")] + [0.0] * 20
            # PX4 v1.15: velocity in the local NED frame, child_frame_id MAV_FRAME_LOCAL_NED
            return mav.odometry_encode(s.now_us, S.MAV_FRAME_LOCAL_NED, S.MAV_FRAME_LOCAL_NED, *m.pos,
                                       [float(v) for v in m.q], *[float(v) for v in m.vel], *m.rates,
                                       nan21, nan21, 0, S.MAV_ESTIMATOR_TYPE_NAIVE, 100)
        if name == "HIGHRES_IMU":
            if not m.att_ok:
                return None
            alt = self.home.alt_m + (-m.pos[2] if m.pos_ok else 0.0)
            press = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
            mag = m.R.T @ np.array([0.21, 0.015, 0.42])
            return mav.highres_imu_encode(s.now_us, *m.acc, *m.rates, *[float(v) for v in mag], press, 0.0,
                                          alt, 25.0, IMU_ALL_FIELDS, 0)
        if name == "ALTITUDE":
            if not m.pos_ok:
                return None
            d = m.pos[2]
            amsl = self.home.alt_m - d
            return mav.altitude_encode(s.now_us, amsl, amsl, -d, -d, -d, float("nan"))
        if name == "SYS_STATUS":
            health = ALL_SENSOR_BITS
            if not m.gyro_ok:
                health &= ~_GYRO_BITS
            if not m.att_ok:
                health &= ~_ATT_BITS
            if not m.pos_ok:
                health &= ~_POS_BITS
            if not prearm_ok:
                health &= ~PREARM_BIT
            return mav.sys_status_encode(ALL_SENSOR_BITS, ALL_SENSOR_BITS, health, 100, 16000, -1, 100,
                                         0, 0, 0, 0, 0, 0)
        if name == "EXTENDED_SYS_STATE":
            return mav.extended_sys_state_encode(S.MAV_VTOL_STATE_UNDEFINED, vehicle.landed_state)
        if name == "HOME_POSITION":
            return self.home_position(s.now_us)
        if name == "BATTERY_STATUS":
            cells = [4000] * 4 + [65535] * 6
            return mav.battery_status_encode(0, S.MAV_BATTERY_FUNCTION_ALL, S.MAV_BATTERY_TYPE_LIPO, 2500,
                                             cells, -1, -1, -1, 100)
        if name == "TIMESYNC":
            return mav.timesync_encode(0, s.now_us * 1000)
        return None

    def home_position(self, now_us: int):
        h = self.home
        return self.mav.home_position_encode(int(round(h.lat_deg * 1e7)), int(round(h.lon_deg * 1e7)),
                                             int(round(h.alt_m * 1000)), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                             0.0, 0.0, 0.0, now_us)

    def autopilot_version(self):
        return self.mav.autopilot_version_encode(CAPABILITIES, PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                 0x26AC, 0x0011, 1, [0] * 18)
