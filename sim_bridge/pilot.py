"""A hover pilot: a companion stand-in that holds a vehicle at a fixed altitude over MAVLink.

The fuzz campaign (:mod:`sim_bridge.fuzz`) flies it while it fuzzes the simulator; the soak and
fuzz benchmarks use it too.
"""
from __future__ import annotations

import threading
import time

from pymavlink.dialects.v20 import common as mavlink

from companion.base.px4 import Main, custom_mode
from sim_bridge.peer import Client


HOVER_CONTROL = 1.5 * 9.81 / 6 / 8.0  # default vehicle, linear 0..8 N curve
# SET_ATTITUDE_TARGET type_mask: attitude and thrust used, body rates ignored
RATES_IGNORED = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                 | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                 | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)


class HoverPilot:
    """A companion stand-in for long runs: streams SET_ATTITUDE_TARGET (level attitude, thrust from a
    PD loop on LOCAL_POSITION_NED altitude) at ``rate_hz``, enters OFFBOARD, arms, and holds
    ``alt_m``; watches heartbeats and ATTITUDE (gaps, rates) in a thread. Bounded: ``max_s``."""

    def __init__(self, url: str, alt_m: float = 2.0, rate_hz: float = 50.0, signing_key=None,
                 sysid: int = 255, compid: int = 190, max_s: float = 7200.0):
        self.cl = Client(url, sysid=sysid, compid=compid, signing_key=signing_key)
        self.alt_ref, self.period, self.max_s = alt_m, 1.0 / rate_hz, max_s
        self.alt = 0.0
        self.vup = 0.0
        self.armed = self.offboard = False
        self.failsafe_seen = False
        self.last_hb = None
        self.last_att = None
        self.t_mark = None
        self._reset_marks()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True, name="hover-pilot")
        self.setpoints_sent = 0
        self.commands_sent = 0

    @property
    def datagrams_sent(self) -> int:
        return self.setpoints_sent + self.commands_sent

    def _reset_marks(self) -> None:
        self.max_hb_gap = 0.0
        self.max_att_gap = 0.0
        self.att_count = 0
        self.att_per_s: dict[int, int] = {}
        self.failsafe_seen = False
        self.t_mark = time.monotonic()

    def mark(self) -> None:
        """Start the measured window (gaps, rates, failsafe) now."""
        self._reset_marks()

    def start(self) -> "HoverPilot":
        self.thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5)
        self.cl.close()

    def wait_hover(self, timeout: float = 30.0, alive=None) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if alive is not None and not alive():
                return False
            if self.armed and self.offboard and abs(self.alt - self.alt_ref) < 0.3:
                return True
            time.sleep(0.05)
        return False

    def _on(self, m, now: float) -> None:
        t = m.get_type()
        if t == "HEARTBEAT" and m.get_srcComponent() == 1:
            if self.last_hb is not None:
                self.max_hb_gap = max(self.max_hb_gap, now - self.last_hb)
            self.last_hb = now
            self.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.offboard = m.custom_mode == custom_mode(Main.OFFBOARD)
            if m.system_status == mavlink.MAV_STATE_CRITICAL and self.armed:  # failsafe
                self.failsafe_seen = True
        elif t == "ATTITUDE":
            if self.last_att is not None:
                self.max_att_gap = max(self.max_att_gap, now - self.last_att)
            self.last_att = now
            self.att_count += 1
            sec = int(now - self.t_mark)
            if len(self.att_per_s) < 100_000:
                self.att_per_s[sec] = self.att_per_s.get(sec, 0) + 1
        elif t == "LOCAL_POSITION_NED":
            self.alt, self.vup = -m.z, -m.vz

    def _run(self) -> None:
        t0 = time.monotonic()
        next_sp = t0
        next_cmd = t0 + 0.3
        cl = self.cl
        while not self._stop.is_set() and time.monotonic() - t0 < self.max_s:
            now = time.monotonic()
            cl._pump(max(0.0, min(0.01, next_sp - now)))
            now = time.monotonic()
            while cl.queue:
                self._on(cl.queue.pop(0), now)
            if now >= next_sp:
                next_sp += self.period
                if now - next_sp > 0.5:
                    next_sp = now + self.period
                thrust = HOVER_CONTROL * 1.0 + 0.08 * (self.alt_ref - self.alt) - 0.12 * self.vup
                thrust = min(0.6, max(0.1, thrust))
                # level attitude, yaw 0, body rates ignored
                cl.send(cl.mav.set_attitude_target_encode(0, 1, 1, RATES_IGNORED, [1, 0, 0, 0], 0, 0, 0, thrust))
                self.setpoints_sent += 1
            if now >= next_cmd and self.setpoints_sent >= 10:
                next_cmd = now + 0.5
                if not self.offboard:
                    cl.send(cl.mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                       mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Main.OFFBOARD,
                                                       0, 0, 0, 0, 0))
                    self.commands_sent += 1
                elif not self.armed:
                    cl.send(cl.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
                    self.commands_sent += 1

    def summary(self, since_mark: bool = False) -> dict:
        now = time.monotonic()
        span = now - self.t_mark if since_mark else None
        full = sorted(self.att_per_s.items())[1:-1]  # whole seconds only
        return {
            "armed": self.armed, "offboard": self.offboard, "alt_m": round(self.alt, 3),
            "failsafe_seen": self.failsafe_seen,
            "max_heartbeat_gap_s": round(max(self.max_hb_gap, (now - self.last_hb) if self.last_hb else 0.0), 3),
            "max_attitude_gap_s": round(max(self.max_att_gap, (now - self.last_att) if self.last_att else 0.0), 3),
            "attitude_rate_hz": round(self.att_count / span, 1) if span else None,
            "attitude_min_1s_hz": min((c for _, c in full), default=None),
            "setpoints_sent": self.setpoints_sent,
        }
