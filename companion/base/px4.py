"""PX4's flight-mode numbers and how PX4 encodes them in HEARTBEAT (pure, no I/O).

``custom_mode = main << 16 | sub << 24``; ``base_mode`` always has CUSTOM_MODE_ENABLED (1) and
SAFETY_ARMED (128) when armed. Numbers as in PX4's ``px4_custom_mode.h``, read from pymavlink's
``mavutil`` (its ``PX4_CUSTOM_*``).
"""
from __future__ import annotations

from enum import IntEnum

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink


#: PX4's main modes (``Main.OFFBOARD`` = 6, ...) and AUTO's sub modes (``AutoSub.LAND`` = 6, ...)
Main = IntEnum("Main", {m: getattr(mavutil, f"PX4_CUSTOM_MAIN_MODE_{m}") for m in (
    "MANUAL", "ALTCTL", "POSCTL", "AUTO", "ACRO", "OFFBOARD", "STABILIZED")}, module=__name__)
AutoSub = IntEnum("AutoSub", {"NONE": 0} | {m: getattr(mavutil, f"PX4_CUSTOM_SUB_MODE_AUTO_{m}") for m in (
    "READY", "TAKEOFF", "LOITER", "MISSION", "RTL", "LAND")}, module=__name__)

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MAV_MODE_FLAG_SAFETY_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED

# MAV_STATE
UNINIT, STANDBY, ACTIVE, CRITICAL = (mavlink.MAV_STATE_UNINIT, mavlink.MAV_STATE_STANDBY, mavlink.MAV_STATE_ACTIVE,
                                     mavlink.MAV_STATE_CRITICAL)


def custom_mode(main: int, sub: int = 0) -> int:
    return (int(main) << 16) | (int(sub) << 24)


def decode_custom_mode(cm: int) -> tuple[int, int]:
    return (cm >> 16) & 0xFF, (cm >> 24) & 0xFF


def base_mode(armed: bool) -> int:
    return MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)


def mode_name(main: int, sub: int = 0) -> str:
    try:
        m = Main(main)
    except ValueError:
        return f"UNKNOWN({main},{sub})"
    if m is Main.AUTO:
        try:
            return f"AUTO.{AutoSub(sub).name}"
        except ValueError:
            return f"AUTO.UNKNOWN({sub})"
    return m.name
