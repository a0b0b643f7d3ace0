"""Per-link telemetry stream scheduler on an integer microsecond clock (pure, no I/O).

Default rates are PX4's onboard (companion) link profile; a ground-station link uses PX4's
"normal" profile rates. ``set_interval`` implements MAV_CMD_SET_MESSAGE_INTERVAL semantics:
interval > 0 in microseconds, 0 back to the default, -1 off.
"""
from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

# message name -> (id, onboard Hz, normal Hz)
STREAMS: dict[str, tuple[int, float, float]] = {
    "HEARTBEAT": (mavlink.MAVLINK_MSG_ID_HEARTBEAT, 1.0, 1.0),
    "SYS_STATUS": (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 5.0, 1.0),
    "ATTITUDE": (mavlink.MAVLINK_MSG_ID_ATTITUDE, 100.0, 15.0),
    "ATTITUDE_QUATERNION": (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 50.0, 10.0),
    "LOCAL_POSITION_NED": (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 30.0, 1.0),
    "GLOBAL_POSITION_INT": (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50.0, 5.0),
    "HIGHRES_IMU": (mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 50.0, 0.0),
    "TIMESYNC": (mavlink.MAVLINK_MSG_ID_TIMESYNC, 10.0, 0.0),
    "ALTITUDE": (mavlink.MAVLINK_MSG_ID_ALTITUDE, 10.0, 1.0),
    "BATTERY_STATUS": (mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, 0.5, 0.5),
    "EXTENDED_SYS_STATE": (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0, 1.0),
    "HOME_POSITION": (mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0.5, 0.5),
    "ODOMETRY": (mavlink.MAVLINK_MSG_ID_ODOMETRY, 30.0, 0.0),
}
ID_TO_NAME = {v[0]: k for k, v in STREAMS.items()}
PROFILES = ("onboard", "normal")


def _interval_us(hz: float) -> int:
    return 0 if hz <= 0 else int(round(1e6 / hz))


class StreamScheduler:
    """Which messages are due at time ``now_us``; each stream fires at most once per call."""

    def __init__(self, profile: str = "onboard", overrides_hz: dict[str, float] | None = None):
        if profile not in PROFILES:
            raise ValueError(f"stream profile must be one of {PROFILES}, got {profile!r}")
        col = 1 if profile == "onboard" else 2
        self.default_us = {name: _interval_us(v[col]) for name, v in STREAMS.items()}
        for name, hz in (overrides_hz or {}).items():
            if name not in STREAMS:
                raise ValueError(f"unknown stream {name!r} (have {sorted(STREAMS)})")
            self.default_us[name] = _interval_us(hz)
        self.interval_us = dict(self.default_us)
        self.next_us = {name: 0 for name in STREAMS}
        self._order = list(STREAMS)

    def set_interval(self, msg_id: int, interval_us: float, now_us: int = 0) -> bool:
        """Apply SET_MESSAGE_INTERVAL; False when the message is not a stream here."""
        name = ID_TO_NAME.get(int(msg_id)) if msg_id == msg_id else None
        if name is None:
            return False
        if interval_us == 0:
            self.interval_us[name] = self.default_us[name]
        elif interval_us < 0:
            self.interval_us[name] = 0
        else:
            self.interval_us[name] = max(int(interval_us), 1000)  # at most 1 kHz
        self.next_us[name] = now_us
        return True

    def get_interval_us(self, msg_id: int) -> int:
        name = ID_TO_NAME.get(int(msg_id))
        return -1 if name is None or self.interval_us[name] == 0 else self.interval_us[name]

    def due(self, now_us: int) -> list[str]:
        out = []
        for name in self._order:
            iv = self.interval_us[name]
            if iv and now_us >= self.next_us[name]:
                out.append(name)
                nxt = self.next_us[name] + iv
                # Fell behind (a pause, or the clock jumped): re-phase instead of bursting.
                self.next_us[name] = nxt if nxt > now_us else now_us + iv
        return out
