"""The PX4-like vehicle state machine: arming, modes, offboard rules, failsafe (pure, no I/O).

Everything here runs on a clock handed in as integer microseconds (``now_us``), so it can be
unit-tested without sockets or sleeps. The shell (:mod:`sim_bridge.simulator`) feeds it
setpoint arrivals, commands and the landed state, and asks it what the motors should do.

PX4 rules emulated (``commander``):
- OFFBOARD (as PX4 >= 1.14): accepted at any time while disarmed (the vehicle is then not armable,
  system_status UNINIT, until setpoints arrive); armed, and arming in it, need a setpoint younger
  than ``COM_OF_LOSS_T``. Disarmed, a stream that stops leaves the mode as it is.
- In OFFBOARD, no setpoint for ``COM_OF_LOSS_T`` -> leave offboard and apply ``COM_OBL_RC_ACT``
  (failsafe: system_status CRITICAL while it lasts). Without RC, 0/1/2 (Position/Altitude/
  Manual; PX4's default is 0) enter that mode, which descends and lands (PX4's RC-loss
  behaviour); 3 (Return) is flown as Land here.
- Land: descend, then disarm after ``COM_DISARM_LAND`` on the ground. Armed but never taken off:
  disarm after ``COM_DISARM_PRFLT``, in every mode (OFFBOARD with setpoints streaming too).
- Not ready to arm for ``SIM_BOOT_S`` after boot (system_status UNINIT, as PX4 until its
  pre-flight checks pass); disarmed in OFFBOARD without a setpoint stream: UNINIT too.
- Modes that need an RC (MANUAL, ALTCTL, POSCTL, ACRO, STABILIZED) are refused: no RC here.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from enum import Enum

from pymavlink.dialects.v20 import common as mavlink

from companion.base import px4 as pm
from sim_bridge.params import ParamStore

log = logging.getLogger(__name__)

# MAV_RESULT of a command
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
FAILED = mavlink.MAV_RESULT_FAILED
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces a disarm (PX4's commander)

RC_MODES = {pm.Main.MANUAL, pm.Main.ALTCTL, pm.Main.POSCTL, pm.Main.ACRO, pm.Main.STABILIZED}
AUTO_SUBS = {pm.AutoSub.TAKEOFF, pm.AutoSub.LOITER, pm.AutoSub.LAND, pm.AutoSub.RTL}


class Output(Enum):
    """What drives the motors this step."""

    OFF = "off"              # disarmed: zero thrust
    IDLE = "idle"            # armed on the ground, not in offboard: motors at idle
    OFFBOARD = "offboard"    # the latest setpoint (actuator or attitude/rates)
    HOLD = "hold"            # hold the position captured on entry
    LAND = "land"            # descend at MPC_LAND_SPEED
    TAKEOFF = "takeoff"      # climb to MIS_TAKEOFF_ALT above home


@dataclass
class Vehicle:
    params: ParamStore = field(default_factory=ParamStore)
    armed: bool = False
    main: int = pm.Main.AUTO
    sub: int = pm.AutoSub.LOITER
    failsafe: bool = False
    landed: bool = True
    last_setpoint_us: int | None = None
    armed_at_us: int = 0
    taken_off: bool = False
    ground_since_us: int | None = None
    booting: bool = False  # within SIM_BOOT_S of boot: pre-flight checks not passed yet
    offboard_signal: bool = False  # a setpoint younger than 0.5 s at the last update
    events: list[tuple[int, str]] = field(default_factory=list)

    # ------------------------------------------------------------------ queries
    @property
    def custom_mode(self) -> int:
        return pm.custom_mode(self.main, self.sub if self.main == pm.Main.AUTO else 0)

    @property
    def base_mode(self) -> int:
        return pm.base_mode(self.armed)

    @property
    def system_status(self) -> int:
        if self.armed and self.failsafe:
            return mavlink.MAV_STATE_CRITICAL
        if self.armed:
            return mavlink.MAV_STATE_ACTIVE
        if self.booting or (self.main == pm.Main.OFFBOARD and not self.offboard_signal):
            return mavlink.MAV_STATE_UNINIT  # PX4: pre-flight checks failing (not armable)
        return mavlink.MAV_STATE_STANDBY

    @property
    def mode_name(self) -> str:
        return pm.mode_name(self.main, self.sub if self.main == pm.Main.AUTO else 0)

    @property
    def landed_state(self) -> int:
        if self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.armed and self.main == pm.Main.AUTO and self.sub == pm.AutoSub.LAND:
            return mavlink.MAV_LANDED_STATE_LANDING  # (PX4 reports IN_AIR during its RC-less Position descent)
        if self.armed and self.main == pm.Main.AUTO and self.sub == pm.AutoSub.TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def setpoints_fresh(self, now_us: int) -> bool:
        """A setpoint younger than COM_OF_LOSS_T (PX4's offboard signal)."""
        return (self.last_setpoint_us is not None
                and now_us - self.last_setpoint_us < self.params["COM_OF_LOSS_T"] * 1e6)

    def prearm_ok(self, now_us: int, sensors_ok: bool = True) -> bool:
        return self._prearm_failure(now_us, sensors_ok) is None

    def output(self) -> Output:
        if not self.armed:
            return Output.OFF
        if self.main == pm.Main.OFFBOARD:
            return Output.OFFBOARD
        if self.main == pm.Main.AUTO and self.sub in (pm.AutoSub.LAND, pm.AutoSub.RTL):
            return Output.LAND
        if self.main in RC_MODES:  # entered by the offboard-loss failsafe: without RC, PX4 descends
            return Output.LAND
        if self.main == pm.Main.AUTO and self.sub == pm.AutoSub.TAKEOFF:
            return Output.TAKEOFF
        return Output.IDLE if self.landed else Output.HOLD

    # ------------------------------------------------------------------ inputs
    def on_setpoint(self, now_us: int) -> None:
        self.last_setpoint_us = now_us

    def arm(self, now_us: int, arm: bool, force: bool = False, sensors_ok: bool = True) -> int:
        if arm:
            if self.armed:
                return ACCEPTED
            why = None if force else self._prearm_failure(now_us, sensors_ok)
            if why:
                self._event(now_us, f"arming refused: {why}")
                return TEMPORARILY_REJECTED
            self.armed, self.armed_at_us, self.taken_off, self.failsafe = True, now_us, False, False
            self.ground_since_us = None
            self._event(now_us, f"armed in {self.mode_name}")
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not self.landed and not force:
            self._event(now_us, "disarm refused: not landed")
            return TEMPORARILY_REJECTED
        self._disarm(now_us, "disarm command")
        return ACCEPTED

    def set_mode(self, now_us: int, base: float, main: float, sub: float) -> int:
        if not int(base) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return DENIED
        try:
            main_m = pm.Main(int(main))
        except ValueError:
            return DENIED
        sub_i = int(sub)
        if main_m == pm.Main.AUTO:
            if sub_i not in {int(s) for s in AUTO_SUBS}:
                return DENIED if sub_i not in {int(s) for s in pm.AutoSub} else TEMPORARILY_REJECTED
            if sub_i == pm.AutoSub.TAKEOFF and (not self.armed or not self.landed):
                return TEMPORARILY_REJECTED
        elif main_m in RC_MODES:
            self._event(now_us, f"mode {main_m.name} refused: no RC")
            return TEMPORARILY_REJECTED
        elif main_m == pm.Main.OFFBOARD and self.armed and not self.setpoints_fresh(now_us):
            self._event(now_us, "OFFBOARD refused: no setpoint stream")
            return TEMPORARILY_REJECTED
        self._switch(now_us, int(main_m), sub_i if main_m == pm.Main.AUTO else 0)
        self.failsafe = False
        return ACCEPTED

    def update(self, now_us: int, on_ground: bool, at_takeoff_alt: bool = False) -> None:
        """Advance the timers: offboard loss, landing and pre-flight disarm, landed state."""
        self.landed = on_ground
        if not on_ground and self.armed:
            self.taken_off = True
        p = self.params
        self.booting = now_us < p["SIM_BOOT_S"] * 1e6
        self.offboard_signal = self.setpoints_fresh(now_us)
        if self.main == pm.Main.OFFBOARD and self.armed:
            last = self.last_setpoint_us if self.last_setpoint_us is not None else -10**12
            if now_us - last > p["COM_OF_LOSS_T"] * 1e6:
                self._offboard_lost(now_us)
        if self.armed and self.main == pm.Main.AUTO and self.sub == pm.AutoSub.TAKEOFF and at_takeoff_alt:
            self._switch(now_us, pm.Main.AUTO, pm.AutoSub.LOITER)
        if not self.armed:
            self.ground_since_us = None
            return
        if on_ground:
            if self.ground_since_us is None:
                self.ground_since_us = now_us
            on_ground_s = (now_us - self.ground_since_us) / 1e6
            landing = (self.main == pm.Main.AUTO and self.sub in (pm.AutoSub.LAND, pm.AutoSub.RTL)) or self.main in RC_MODES
            t_land = p["COM_DISARM_LAND"]
            if self.taken_off and t_land >= 0 and on_ground_s >= t_land and (landing or self.main != pm.Main.OFFBOARD):
                self._disarm(now_us, "landed")
                return
            t_pre = p["COM_DISARM_PRFLT"]
            if (not self.taken_off and t_pre >= 0
                    and not (self.main == pm.Main.AUTO and self.sub == pm.AutoSub.TAKEOFF)
                    and (now_us - self.armed_at_us) / 1e6 >= t_pre):
                self._disarm(now_us, "not taken off (COM_DISARM_PRFLT)")
        else:
            self.ground_since_us = None

    # ------------------------------------------------------------------ internals
    def _prearm_failure(self, now_us: int, sensors_ok: bool) -> str | None:
        if not self.landed:
            return "not landed"
        if self.booting:
            return "pre-flight checks not passed yet (booting)"
        if not sensors_ok:
            return "sensors unhealthy"
        if self.main == pm.Main.OFFBOARD and not self.setpoints_fresh(now_us):
            return "offboard without setpoints"
        if self.main == pm.Main.AUTO and self.sub in (pm.AutoSub.LAND, pm.AutoSub.RTL):
            return f"cannot arm in {self.mode_name}"
        return None

    def _offboard_lost(self, now_us: int) -> None:
        if not self.armed:
            self._switch(now_us, pm.Main.AUTO, pm.AutoSub.LOITER)
            self._event(now_us, "offboard setpoints lost while disarmed: Hold")
            return
        act = int(self.params["COM_OBL_RC_ACT"])
        self.failsafe = True
        self._event(now_us, f"failsafe: offboard setpoints lost, COM_OBL_RC_ACT={act}")
        if act in (6, 7):
            self._switch(now_us, pm.Main.AUTO, pm.AutoSub.LOITER)
            self._disarm(now_us, "failsafe " + ("terminate" if act == 6 else "disarm"), force=True)
        elif act in (3, 4):
            self._switch(now_us, pm.Main.AUTO, pm.AutoSub.RTL if act == 3 else pm.AutoSub.LAND)
        elif act in (0, 1, 2):  # Position / Altitude / Manual: without RC, PX4 descends and lands
            self._switch(now_us, (pm.Main.POSCTL, pm.Main.ALTCTL, pm.Main.MANUAL)[act], 0)
        else:
            self._switch(now_us, pm.Main.AUTO, pm.AutoSub.LOITER)

    def _switch(self, now_us: int, main: int, sub: int) -> None:
        if (main, sub) != (self.main, self.sub):
            old = self.mode_name
            self.main, self.sub = main, sub
            self._event(now_us, f"mode {old} -> {self.mode_name}")

    def _disarm(self, now_us: int, why: str, force: bool = False) -> None:
        self.armed = False
        self.failsafe = False if not force else self.failsafe
        self.ground_since_us = None
        self._event(now_us, f"disarmed ({why})")

    def _event(self, now_us: int, text: str) -> None:
        self.events.append((now_us, text))
        if len(self.events) > 1000:
            del self.events[:500]
        log.info("t=%.3f s %s", now_us / 1e6, text)
