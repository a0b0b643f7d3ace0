"""A small PX4-like parameter store for the PARAM protocol (pure, no I/O).

PX4 sends INT32 parameters bytewise: the 4 bytes of the int32 reinterpreted as the float field of
PARAM_VALUE / PARAM_SET (MAVSDK decodes them that way for PX4). REAL32 parameters are plain floats.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20.common import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32


@dataclass
class ParamDef:
    name: str
    default: float
    ptype: int
    lo: float
    hi: float
    doc: str


# name, default, type, min, max, description
PARAM_DEFS: tuple[ParamDef, ...] = (
    ParamDef("COM_OF_LOSS_T", 1.0, MAV_PARAM_TYPE_REAL32, 0.0, 60.0,
             "offboard setpoint loss timeout [s]"),
    ParamDef("COM_OBL_RC_ACT", 0, MAV_PARAM_TYPE_INT32, 0, 7,
             "offboard loss action: 0 Position 1 Altitude 2 Manual 3 Return 4 Land 5 Hold "
             "6 Terminate 7 Disarm (PX4's default 0; without RC, 0-2 enter that mode and descend "
             "and land as PX4 does; 3 lands here)"),
    ParamDef("COM_DISARM_LAND", 2.0, MAV_PARAM_TYPE_REAL32, -1.0, 20.0,
             "disarm after landing [s], -1 never"),
    ParamDef("COM_DISARM_PRFLT", 10.0, MAV_PARAM_TYPE_REAL32, -1.0, 60.0,
             "disarm when armed but not taken off [s], -1 never"),
    ParamDef("MPC_LAND_SPEED", 0.7, MAV_PARAM_TYPE_REAL32, 0.1, 5.0, "landing descent speed [m/s]"),
    ParamDef("MIS_TAKEOFF_ALT", 2.5, MAV_PARAM_TYPE_REAL32, 0.5, 100.0, "takeoff altitude [m]"),
    ParamDef("SYS_FAILURE_EN", 1, MAV_PARAM_TYPE_INT32, 0, 1,
             "accept MAV_CMD_INJECT_FAILURE (PX4 default 0; the simulator enables it)"),
    ParamDef("THR_MDL_FAC", 0.0, MAV_PARAM_TYPE_REAL32, 0.0, 1.0,
             "thrust curve: F = Fmin + (Fmax - Fmin) ((1 - k) c + k c^2) for control c in 0..1"),
    ParamDef("SIM_THR_MIN_N", 0.0, MAV_PARAM_TYPE_REAL32, 0.0, 100.0, "motor thrust at control 0 [N]"),
    ParamDef("SIM_THR_MAX_N", 8.0, MAV_PARAM_TYPE_REAL32, 0.1, 100.0, "motor thrust at control 1 [N]"),
    ParamDef("SIM_FAIL_SLOW", 0.5, MAV_PARAM_TYPE_REAL32, 0.0, 1.0,
             "loss of effectiveness applied by INJECT_FAILURE type SLOW"),
    ParamDef("SIM_BOOT_S", 0.0, MAV_PARAM_TYPE_REAL32, 0.0, 120.0,
             "not ready to arm for this long after boot: system_status UNINIT, arming refused, no "
             "ATTITUDE/ATTITUDE_QUATERNION/GLOBAL_POSITION_INT (PX4 SITL SIH: about 35 s)"),
    ParamDef("MC_RATE_K", 20.0, MAV_PARAM_TYPE_REAL32, 0.1, 200.0,
             "simulator rate controller bandwidth [1/s]"),
    ParamDef("MC_ATT_K", 6.0, MAV_PARAM_TYPE_REAL32, 0.1, 50.0,
             "simulator attitude controller gain [1/s]"),
)


def float_to_wire(value: float, ptype: int) -> float:
    if ptype == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def wire_to_value(raw: float, ptype: int) -> float:
    if ptype == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


class ParamStore:
    """Named values with types and ranges; :meth:`set` validates and returns the stored value."""

    def __init__(self, overrides: dict[str, float] | None = None):
        self.defs = {d.name: d for d in PARAM_DEFS}
        self.names = [d.name for d in PARAM_DEFS]
        self.values = {d.name: float(d.default) for d in PARAM_DEFS}
        for k, v in (overrides or {}).items():
            if not self.set(k, v):
                raise ValueError(f"parameter {k}: cannot set to {v!r} (unknown, not finite or out of range)")

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def set(self, name: str, value: float) -> bool:
        d = self.defs.get(name)
        if d is None or not isinstance(value, (int, float)) or not math.isfinite(value):
            return False
        if not (d.lo <= value <= d.hi):
            return False
        self.values[name] = float(int(value)) if d.ptype == MAV_PARAM_TYPE_INT32 else float(value)
        return True

    def set_from_wire(self, name: str, raw: float, ptype: int) -> bool:
        d = self.defs.get(name)
        if d is None:
            return False
        # Accept either encoding of an INT32: bytewise (PX4 / MAVSDK) or a plain float cast.
        if d.ptype == MAV_PARAM_TYPE_INT32 and ptype == MAV_PARAM_TYPE_INT32:
            return self.set(name, wire_to_value(raw, ptype))
        return self.set(name, raw)

    def wire(self, name: str) -> tuple[str, float, int, int, int]:
        """(param_id, param_value on the wire, param_type, count, index) for PARAM_VALUE."""
        d = self.defs[name]
        return name, float_to_wire(self.values[name], d.ptype), d.ptype, len(self.names), self.index(name)
