"""PX4's flight-mode numbers and how PX4 encodes them in HEARTBEAT (pure, no I/O).

``custom_mode = main << 16 | sub << 24``; ``base_mode`` always has CUSTOM_MODE_ENABLED (1) and
SAFETY_ARMED (128) when armed. Numbers as in PX4's ``px4_custom_mode.h``.
"""
from __future__ import annotations

from enum import IntEnum


class Main(IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSub(IntEnum):
    NONE = 0
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128

# MAV_STATE
UNINIT, STANDBY, ACTIVE, CRITICAL = 0, 3, 4, 5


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
