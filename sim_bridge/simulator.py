"""The simulator shell: plant + vehicle state machine + links, on a lockstep or real-time clock.

:class:`Simulator` owns the plant (``sim_bridge.plants.make_plant``: ``paper``, ``matched`` or
``realistic``), the PX4-like
:class:`~sim_bridge.vehicle.Vehicle`, the :class:`~sim_bridge.control.FlightController` and one
:class:`~sim_bridge.link.VehicleLink` (with its own stream scheduler) per connection. ``handle()`` and
``step()`` do no socket I/O of their own beyond ``link.send``, so tests can drive them with fake
links; ``run()`` is the select loop.

Clocks (``now_us`` is the vehicle's boot clock, ``plant.t`` the scenario time):
- lockstep: each setpoint message advances the plant by one ``dt`` and the telemetry due at the
  new time goes out at once; a setpoint stamped with the time of an older state (an answer to a
  state the plant has left: the companion stamps its setpoints so) is taken as the command without
  a step (``late_setpoints``). If no setpoint arrives for ``lockstep_fallback_s`` of wall time the
  clock falls back to real time: while armed or airborne the plant keeps stepping (so a setpoint
  loss still ends in the failsafe); while disarmed on the ground only the boot clock and the
  telemetry advance (the plant, its noise generator and the scenario time stand still), so a
  flight driven by a deterministic client is identical run to run.
- realtime: the plant steps every ``dt`` on the wall clock, commands are held between arrivals.

Who may command (``settings.security``): MAVLink 2 signing and a sender allowlist on every link
(:mod:`companion.base.security`; rejected frames never reach :meth:`handle`). Offboard ownership: on
entering OFFBOARD the sender of the mode command takes offboard control if it has streamed
setpoints itself in the last 0.5 s, else the sender of the latest setpoint does; while in
OFFBOARD, setpoints of any other sender are ignored (counted ``foreign_setpoints``; they neither
refresh the offboard-loss timer nor step the lockstep clock). Commands (mode changes, disarm) from
other senders are still honoured, as PX4 does for a GCS. Leaving OFFBOARD releases the ownership.
Every received setpoint with a NaN/inf field is counted (``nonfinite_setpoints``) before it is
dropped.
"""
from __future__ import annotations

import csv
import logging
import math
import os
import select
import threading
import time
from collections import Counter

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.base import px4 as pm
from companion.base.config import ScenarioConfig, VehicleConfig
from companion.base.security import Allowlist, LinkPolicy, RateLimitedLog, load_key
from companion.base.layout import NX, PSI, PZ, STATE_NAMES, VZ
from sim_bridge import control as ctl
from sim_bridge.link import COMPID, SYSID, VehicleLink
from sim_bridge.params import ParamStore
from sim_bridge.plant.faults import FaultSchedule
from sim_bridge.plants import make_plant, resolve as resolve_plant
from sim_bridge.settings import SimBridgeConfig
from sim_bridge.streams import STREAMS, StreamScheduler
from sim_bridge.telemetry import Home, Snapshot, TelemetryBuilder
from sim_bridge.vehicle import (ACCEPTED, DENIED, FAILED, FORCE_MAGIC, TEMPORARILY_REJECTED, UNSUPPORTED, Output,
                                Vehicle)

log = logging.getLogger(__name__)

PENDING_OFFBOARD_S = 0.2
SPIN_S = 0.0003  # real-time loop: busy-wait this much before a deadline
SETPOINT_TYPES = ("SET_ACTUATOR_CONTROL_TARGET", "SET_ATTITUDE_TARGET")
MAX_SENDERS = 16  # setpoint senders remembered (for the offboard owner choice)
# the commands acted on that read parameters, and how many leading ones (a NaN/inf there: DENIED)
PARAMS_READ = {mavlink.MAV_CMD_COMPONENT_ARM_DISARM: 1, mavlink.MAV_CMD_DO_SET_MODE: 3,
               mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: 2, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: 1,
               mavlink.MAV_CMD_REQUEST_MESSAGE: 1, mavlink.MAV_CMD_INJECT_FAILURE: 3}
#: every command the simulator acts on (others: MAV_RESULT_UNSUPPORTED)
HANDLED_COMMANDS = frozenset(PARAMS_READ) | {mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_TAKEOFF,
                                             mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES}
# the requests answered with a message: PX4 sends the message before its COMMAND_ACK
REQUEST_COMMANDS = (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES)
IGNORED_TYPES = {"HEARTBEAT", "MANUAL_CONTROL", "SYSTEM_TIME", "REQUEST_DATA_STREAM", "RADIO_STATUS",
                 "COMMAND_ACK", "PING"}


def try_realtime_priority(priority: int) -> bool:
    """SCHED_FIFO at ``priority`` for this process (real-time clock on a loaded machine); False
    when the OS refuses (no privilege) -- the simulator then runs at normal priority."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (OSError, AttributeError, ValueError) as err:
        log.warning("real-time priority %d refused: %s", priority, err)
        return False
    log.info("running with SCHED_FIFO priority %d", priority)
    return True


def _int(x: float, default: int = 0) -> int:
    """An int from a command parameter; NaN (MAVSDK's 'unused') and inf give ``default``."""
    return int(x) if isinstance(x, (int, float)) and math.isfinite(x) else default


LATE_ANSWER_MS = 1000  # lockstep: a stamped setpoint this much older than the plant is an old answer


class GroundTruth:
    """CSV of the true state after every physics step (t, state, motor commands, faults, mode)."""

    def __init__(self, path, n_motors: int):
        self.f = open(path, "w", newline="")
        self.w = csv.writer(self.f)
        self.w.writerow(["t_s", *STATE_NAMES, *[f"u{i + 1}_n" for i in range(n_motors)],
                         *[f"theta{i + 1}" for i in range(n_motors)], "armed", "mode"])

    def write(self, t, X, u, theta, armed, mode) -> None:
        self.w.writerow([repr(round(t, 9)), *map(repr, X.tolist()), *map(repr, u.tolist()),
                         *map(repr, theta.tolist()), int(armed), mode])

    def close(self) -> None:
        self.f.close()


class Simulator:
    def __init__(self, settings: SimBridgeConfig, vehicle_cfg: VehicleConfig,
                 scenario: ScenarioConfig | None = None, links: list[VehicleLink] | None = None,
                 ground_truth_path=None):
        self.settings = settings
        self.vcfg = vehicle_cfg
        self.scenario = scenario
        self.dt = settings.dt_s
        self.dt_us = int(round(settings.dt_s * 1e6))
        seed = settings.seed if settings.seed is not None else (scenario.seed if scenario else 0)
        self.seed = seed
        self.params = ParamStore({"SIM_THR_MIN_N": vehicle_cfg.thrust_min_n,
                                  "SIM_THR_MAX_N": vehicle_cfg.thrust_max_n, **settings.params})
        n = vehicle_cfg.n_motors
        faults = FaultSchedule(scenario.actuator_faults if scenario else None, n)
        x0 = np.zeros(NX)
        if scenario is not None:
            x0[PSI] = scenario.initial.yaw_rad  # on the ground at home, heading from the scenario
        self.plant_name = resolve_plant(settings.plant, scenario.plant if scenario else None)
        self.plant = make_plant(self.plant_name, vehicle_cfg, scenario.plant if scenario else None, faults, seed,
                                x0, scenario.sensor_faults if scenario else None)
        self.vehicle = Vehicle(self.params)
        self.fc = ctl.FlightController(vehicle_cfg, self.params)
        self.home = Home(settings.home.lat_deg, settings.home.lon_deg, settings.home.alt_m)
        self.links: list[VehicleLink] = []
        self.schedulers: dict[int, StreamScheduler] = {}
        self.builders: dict[int, TelemetryBuilder] = {}
        for link in links or []:
            self.add_link(link)
        self.counters: Counter = Counter()
        self.now_us = 0
        self.setpoint: ctl.ActuatorSetpoint | ctl.AttitudeSetpoint | None = None
        self.u_cmd = np.zeros(n)
        self.y = self.plant.measure()
        self.snapshot = self._snapshot()
        self._measured = None
        self._last_output = Output.OFF
        self.gt = GroundTruth(ground_truth_path, n) if ground_truth_path else None
        self.jitter_s: list[float] = []
        self.steps = 0
        self._stop = threading.Event()
        self._pending = None  # an offboard command waiting for the setpoint sent just before it
        self.offboard_owner: tuple[int, int] | None = None
        self._sp_by_sender: dict[tuple[int, int], tuple[int, object]] = {}
        self._rlog = RateLimitedLog(log)
        self._key = None
        self._secure_links()

    # ------------------------------------------------------------------ setup
    def _secure_links(self) -> None:
        """Signing / allowlist from ``settings.security`` on every link without a policy yet."""
        sec = self.settings.security
        if self._key is None and (sec.signing_key_file or sec.signing_key_env):
            self._key = load_key(sec.signing_key_file, sec.signing_key_env, sec.allow_insecure_key_file)
        if self._key is None and not sec.allow:
            return
        for i, link in enumerate(self.links):
            if link.policy is None:
                link.set_policy(LinkPolicy(self._key, Allowlist.parse(sec.allow)), link_id=i)
        if self.links:
            log.info("links secured: signing %s, allowlist %s", "on" if self._key is not None else "off",
                     ",".join(sec.allow) or "*")

    def add_link(self, link: VehicleLink) -> None:
        self.links.append(link)
        self.schedulers[id(link)] = StreamScheduler(link.profile, self.settings.stream_rates_hz)
        self.builders[id(link)] = TelemetryBuilder(link.mav, self.home if hasattr(self, "home") else Home(),
                                                   self.vcfg.gravity_mps2, self.vcfg.mass_kg)

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        if self.gt:
            self.gt.close()
            self.gt = None
        for link in self.links:
            link.close()
            if link.tlog is not None:
                link.tlog.close()
                link.tlog = None

    def stats(self) -> dict:
        out = dict(self.counters)
        for link in self.links:
            for k, v in link.stats().items():
                out[f"{link.name}.{k}"] = v
        out["steps"] = self.steps
        out["offboard_owner"] = "%d:%d" % self.offboard_owner if self.offboard_owner else None
        return out

    def security_summary(self) -> str | None:
        """One line of what was refused (signing, allowlist, foreign setpoints), None if nothing."""
        st = self.stats()
        tot = lambda suffix: sum(v for k, v in st.items() if k.endswith(suffix) and isinstance(v, int))  # noqa: E731
        parts = {"unsigned": tot("signing_rejected_unsigned"), "badly signed": tot("signing_rejected_bad_signature"),
                 "not on the allowlist": tot(".rejected_sender"),
                 "foreign setpoints": st.get("foreign_setpoints", 0),
                 "non-finite setpoints": st.get("nonfinite_setpoints", 0)}
        if not any(parts.values()):
            return None
        return "rejected: " + ", ".join(f"{v} {k}" for k, v in parts.items() if v)

    # ------------------------------------------------------------------ physics
    def _on_ground(self) -> bool:
        X = self.plant.state
        return bool(X[PZ] <= 0.02 and abs(X[VZ]) < 0.5)

    def _sensors_ok(self) -> bool:
        ok = getattr(self.plant, "sensors_ok", None)  # a replayed log reports its own (sim_bridge.replay)
        return ok() if ok is not None else bool(np.all(np.isfinite(self.y)))

    def _motor_command(self) -> np.ndarray:
        X = self.plant.state
        out = self.vehicle.output()
        if out != self._last_output:
            self.fc.hold_pos = None  # re-capture the hold point on a mode change
            if out is Output.TAKEOFF:
                self.fc.capture_hold(X, z=self.params["MIS_TAKEOFF_ALT"])
            self._last_output = out
        if out is Output.OFF:
            return self.fc.off()
        if out is Output.IDLE:
            return self.fc.idle()
        if out is Output.OFFBOARD:
            sp = self.setpoint
            if isinstance(sp, ctl.ActuatorSetpoint):
                return self.fc.from_actuator(sp)
            if isinstance(sp, ctl.AttitudeSetpoint):
                return self.fc.from_attitude(X, sp)
            return self.fc.idle()
        if out is Output.LAND:
            return self.fc.land(X)
        return self.fc.hold(X)  # HOLD and TAKEOFF (hold point at the takeoff altitude)

    def step(self) -> None:
        """One physics step of dt, the vehicle's timers, ground truth, then due telemetry."""
        u = self._motor_command()
        if not np.all(np.isfinite(u)):  # never hand the plant a NaN, whatever went wrong above
            self.counters["nonfinite_commands"] += 1
            u = self.fc.idle()
        self.u_cmd = u
        self.plant.step(u, self.dt)
        self.now_us += self.dt_us
        self.steps += 1
        self.y = self.plant.measure()
        X = self.plant.state
        at_alt = self.fc.hold_pos is not None and abs(X[PZ] - self.fc.hold_pos[2]) < 0.2
        self.vehicle.update(self.now_us, self._on_ground(), at_takeoff_alt=at_alt)
        self._check_owner()
        if self.gt:
            self.gt.write(self.plant.t, X, u, self.plant.theta, self.vehicle.armed,
                          self.vehicle.mode_name)
        self.snapshot = self._snapshot()
        self._measured = None
        self.emit()

    def idle_tick(self) -> None:
        """Lockstep fallback while disarmed on the ground: boot clock and telemetry only."""
        self.now_us += self.dt_us
        self.vehicle.update(self.now_us, self._on_ground())
        self._check_owner()
        self.snapshot.now_us = self.now_us
        self.emit()

    def _snapshot(self) -> Snapshot:
        p = self.plant
        thrust = float(np.sum(p.u_act * (1.0 - p.theta)))
        return Snapshot(self.now_us, p.state.copy(), self.y, thrust, self._on_ground(),
                        getattr(p, "velocity_measured_ned", None))

    # ------------------------------------------------------------------ telemetry
    def emit(self) -> None:
        for link in self.links:
            due = self.schedulers[id(link)].due(self.now_us)
            # a replayed log sends its streams at the log's own sample times (sim_bridge.replay)
            due += [n for n in getattr(self.plant, "fresh_streams", ()) if n not in due]
            if due:
                self._send_streams(link, due)

    def _send_streams(self, link: VehicleLink, names) -> None:
        b = self.builders[id(link)]
        if self._measured is None:
            self._measured = b.measured(self.snapshot)
        prearm = self.vehicle.prearm_ok(self.now_us, self._sensors_ok()) or self.vehicle.armed
        for name in names:
            msg = b.build(name, self.snapshot, self._measured, self.vehicle, prearm)
            if msg is None:
                self.counters[f"dropped_{name}"] += 1
                continue
            link.send(msg)

    # ------------------------------------------------------------------ input
    def handle(self, link: VehicleLink, msg) -> bool:
        """Act on one received message; True when it was a setpoint (lockstep steps on it)."""
        t = msg.get_type()
        try:
            if t in SETPOINT_TYPES:
                return self._handle_setpoint(msg)
            if t in ("COMMAND_LONG", "COMMAND_INT"):
                try:
                    self._handle_command(link, msg)
                except Exception:
                    self._ack(link, msg, FAILED)  # rather than a timeout
                    raise
            elif t.startswith("PARAM_"):
                self._handle_param(link, msg)
            elif t == "TIMESYNC":
                if msg.tc1 == 0:
                    # tc1 = 0 would read as a request: never answer with 0, even at boot
                    link.send(link.mav.timesync_encode(max(1, self.now_us * 1000), msg.ts1))
            elif t not in IGNORED_TYPES:
                self.counters["ignored_messages"] += 1
                log.debug("ignored %s from %d/%d", t, msg.get_srcSystem(), msg.get_srcComponent())
        except Exception:  # a handler bug must not take the vehicle down
            self.counters["handler_errors"] += 1
            log.exception("error handling %s", t)
        return False

    @staticmethod
    def _for_us(msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, SYSID) and tc in (0, COMPID)

    @staticmethod
    def _nonfinite(msg) -> bool:
        if msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
            vals = list(msg.controls)
        else:
            vals = [*msg.q, msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate, msg.thrust]
        return not all(math.isfinite(v) for v in vals)

    def _handle_setpoint(self, msg) -> bool:
        """True when the setpoint was taken (lockstep steps on it)."""
        if self._nonfinite(msg):
            self.counters["nonfinite_setpoints"] += 1
        if not self._for_us(msg):
            self.counters["other_target"] += 1
            return False
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        owner = self.offboard_owner
        if owner is not None and sender != owner and self.vehicle.main == pm.Main.OFFBOARD:
            self.counters["foreign_setpoints"] += 1
            self._rlog(logging.WARNING, "foreign_sp", "ignored %s from %d/%d: offboard control belongs to %d/%d",
                       msg.get_type(), sender[0], sender[1], owner[0], owner[1])
            return False
        if msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET" and msg.group_mlx in (1, 2, 3):
            # Groups 1-3 (controls 8-31) drive nothing here; MAVSDK sends group 1 beside group 0.
            # They still count as an offboard setpoint stream, as in PX4 <= 1.13.
            if not all(math.isfinite(v) for v in msg.controls):
                self.counters["rejected_setpoints"] += 1
                return False
            self.counters["ignored_actuator_groups"] += 1
            self._remember(sender, None)
            self.vehicle.on_setpoint(self.now_us)
            return True
        try:
            if msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
                sp = ctl.parse_actuator_target(msg.group_mlx, list(msg.controls), self.vcfg.n_motors)
            else:
                sp = ctl.parse_attitude_target(msg.type_mask, list(msg.q),
                                               [msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate],
                                               msg.thrust)
        except ctl.SetpointError as err:
            self.counters["rejected_setpoints"] += 1
            self._rlog(logging.WARNING, "bad_sp", "setpoint rejected: %s", err)
            return False
        self.counters["setpoints"] += 1
        self._remember(sender, sp)
        self.setpoint = sp
        self.vehicle.on_setpoint(self.now_us)
        if self.offboard_owner is None and self.vehicle.main == pm.Main.OFFBOARD:
            self._claim_offboard(sender)
        self.retry_pending()
        return True

    # ------------------------------------------------------------------ offboard ownership
    def _remember(self, sender, sp) -> None:
        prev = self._sp_by_sender.pop(sender, None)
        if sp is None and prev is not None:
            sp = prev[1]  # a group-1 message keeps the sender's last group-0 setpoint
        if len(self._sp_by_sender) >= MAX_SENDERS:
            self._sp_by_sender.pop(next(iter(self._sp_by_sender)))
        self._sp_by_sender[sender] = (self.now_us, sp)

    def _claim_offboard(self, cmd_sender=None) -> None:
        """Entering OFFBOARD: the commanding sender if it streams setpoints, else the latest one."""
        mine = self._sp_by_sender.get(cmd_sender) if cmd_sender is not None else None
        if mine is not None and self.now_us - mine[0] < 500_000:
            owner = cmd_sender
        elif self._sp_by_sender:
            owner = next(reversed(self._sp_by_sender))
        else:
            return
        t_us, sp = self._sp_by_sender[owner]
        if sp is not None:
            self.setpoint = sp
        self.vehicle.last_setpoint_us = t_us
        if owner != self.offboard_owner:
            log.info("offboard control taken by %d/%d", *owner)
        self.offboard_owner = owner

    def _check_owner(self) -> None:
        if self.offboard_owner is not None and self.vehicle.main != pm.Main.OFFBOARD:
            log.info("offboard control of %d/%d released (mode %s)", *self.offboard_owner,
                     self.vehicle.mode_name)
            self.offboard_owner = None

    def _ack(self, link: VehicleLink, msg, result: int) -> None:
        self.counters[f"ack_{result}"] += 1
        link.send(link.mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(),
                                              msg.get_srcComponent()))

    def _handle_command(self, link: VehicleLink, msg, retry: bool = False) -> None:
        if not self._for_us(msg):
            self.counters["other_target"] += 1
            return
        self.counters["commands"] += 1
        if msg.get_type() == "COMMAND_INT":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        cmd = msg.command
        v, now = self.vehicle, self.now_us
        follow = None
        used = PARAMS_READ.get(cmd, 0)
        if any(not math.isfinite(x) for x in p[:used]):
            result = DENIED  # a NaN/inf in a parameter the command needs
            self.counters["invalid_commands"] += 1
        elif cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and p[0] not in (0.0, 1.0):
            # PX4: "Unsupported ARM_DISARM param" and no COMMAND_ACK (param1 = 2 must not arm)
            self.counters["unsupported_arm_param"] += 1
            log.info("ARM_DISARM param1 %r: unsupported, not answered (as PX4)", p[0])
            return
        elif cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            # force (FORCE_MAGIC) only forces a disarm: for an arm over MAVLink PX4 still runs its checks
            result = v.arm(now, p[0] == 1.0, force=_int(p[1]) == FORCE_MAGIC and p[0] == 0.0,
                           sensors_ok=self._sensors_ok())
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            result = v.set_mode(now, p[0], p[1], p[2])
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = self.schedulers[id(link)].set_interval(int(p[0]), p[1], now)
            # PX4: an id it does not know -> FAILED; sim-bridge says DENIED for a message it knows
            # but does not stream (PX4 would start streaming it)
            result = ACCEPTED if ok else (DENIED if int(p[0]) in mavlink.mavlink_map else FAILED)
        elif cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            iv = self.schedulers[id(link)].get_interval_us(int(p[0]))
            result = ACCEPTED
            follow = link.mav.message_interval_encode(int(p[0]), iv)
        elif cmd in REQUEST_COMMANDS:
            mid = (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
                   else int(p[0]))
            follow = self._requested(link, mid)
            result = ACCEPTED if follow is not None else DENIED
        elif cmd == mavlink.MAV_CMD_INJECT_FAILURE:
            result = self._inject_failure(p)
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            result = (v.set_mode(now, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, pm.Main.AUTO, pm.AutoSub.LAND)
                      if v.armed else TEMPORARILY_REJECTED)
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            result = v.set_mode(now, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, pm.Main.AUTO, pm.AutoSub.TAKEOFF)
        else:
            result = UNSUPPORTED
            self.counters["unsupported_commands"] += 1
        if (not retry and result == TEMPORARILY_REJECTED and self._wants_offboard(cmd, p)
                and self._pending is None):
            # PX4's commander evaluates commands in its own cycle, after the setpoint that a
            # client sent just before the command has been seen; hold the answer briefly.
            self._pending = (link, msg, time.monotonic() + PENDING_OFFBOARD_S)
            return
        if result == ACCEPTED and self.vehicle.main == pm.Main.OFFBOARD and (
                cmd == mavlink.MAV_CMD_DO_SET_MODE or (cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and p[0] > 0.5)):
            sender = (msg.get_srcSystem(), msg.get_srcComponent())
            if cmd == mavlink.MAV_CMD_DO_SET_MODE or self.offboard_owner is None:
                self._claim_offboard(sender)
        self._check_owner()
        if follow is not None and cmd in REQUEST_COMMANDS:
            link.send(follow)  # PX4 sends a requested message before its COMMAND_ACK
            follow = None
        self._ack(link, msg, result)
        if follow is not None:
            link.send(follow)

    def _wants_offboard(self, cmd: int, p) -> bool:
        if self.vehicle.setpoints_fresh(self.now_us):
            return False
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            return _int(p[1]) == pm.Main.OFFBOARD
        return (cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and p[0] > 0.5
                and self.vehicle.main == pm.Main.OFFBOARD)

    def retry_pending(self, final: bool = False) -> None:
        """Re-evaluate a held offboard command once a setpoint arrived (or give up at its deadline)."""
        if self._pending is None:
            return
        link, msg, deadline = self._pending
        if self.vehicle.setpoints_fresh(self.now_us) or final or time.monotonic() >= deadline:
            self._pending = None
            self._handle_command(link, msg, retry=True)

    def _requested(self, link: VehicleLink, mid: int):
        b = self.builders[id(link)]
        if mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return b.autopilot_version()
        if mid == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            return b.home_position(self.now_us)
        for name, (sid, _, _) in STREAMS.items():
            if sid == mid:
                if self._measured is None:
                    self._measured = b.measured(self.snapshot)
                return b.build(name, self.snapshot, self._measured, self.vehicle,
                               self.vehicle.prearm_ok(self.now_us, self._sensors_ok()))
        return None

    def _inject_failure(self, p) -> int:
        if int(self.params["SYS_FAILURE_EN"]) != 1:
            return DENIED
        unit, ftype, inst = _int(p[0]), _int(p[1]), _int(p[2])
        n = self.vcfg.n_motors
        if unit != mavlink.FAILURE_UNIT_SYSTEM_MOTOR:
            return UNSUPPORTED
        if not 0 <= inst <= n:
            return DENIED
        theta = {mavlink.FAILURE_TYPE_OK: 0.0, mavlink.FAILURE_TYPE_OFF: 1.0,
                 mavlink.FAILURE_TYPE_SLOW: self.params["SIM_FAIL_SLOW"]}.get(ftype)
        if theta is None:
            return UNSUPPORTED
        idx = range(n) if inst == 0 else [inst - 1]
        for i in idx:
            self.plant.faults.extra[i] = theta
        log.info("t=%.3f s injected motor failure type %d on %s (theta=%.2f)", self.plant.t, ftype,
                 "all motors" if inst == 0 else f"motor {inst}", theta)
        return ACCEPTED

    def _handle_param(self, link: VehicleLink, msg) -> None:
        t = msg.get_type()
        if t not in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            self.counters["ignored_messages"] += 1
            return
        if not self._for_us(msg):
            self.counters["other_target"] += 1
            return
        ps = self.params
        if t == "PARAM_REQUEST_LIST":
            names = ps.names
        elif t == "PARAM_REQUEST_READ":
            name = msg.param_id if msg.param_index < 0 else (
                ps.names[msg.param_index] if msg.param_index < len(ps) else None)
            if name not in ps.defs:
                self.counters["unknown_params"] += 1
                return  # PX4 stays silent on an unknown parameter
            names = [name]
        else:
            name = msg.param_id
            if name not in ps.defs:
                self.counters["unknown_params"] += 1
                return
            if not ps.set_from_wire(name, msg.param_value, msg.param_type):
                self.counters["rejected_params"] += 1
                log.warning("PARAM_SET %s = %r rejected", name, msg.param_value)
            names = [name]  # echo the (possibly unchanged) value, as PX4 does
        for name in names:
            pid, val, ptype, count, index = ps.wire(name)
            link.send(link.mav.param_value_encode(pid.encode(), val, ptype, count, index))

    # ------------------------------------------------------------------ loops
    def poll(self, timeout: float) -> int:
        """Wait up to ``timeout`` s for input, handle it; returns setpoints seen. Lockstep steps
        the plant once per setpoint as it is handled."""
        fds = {}
        for link in self.links:
            fd = link.fileno()
            if fd is not None:
                fds[fd] = link
        try:
            ready, _, _ = select.select(list(fds), [], [], max(0.0, timeout)) if fds else ([], [], [])
        except (OSError, ValueError):
            ready = list(fds)
            time.sleep(max(0.0, min(timeout, 0.01)))
        if not fds:
            time.sleep(max(0.0, timeout))
        n_sp = 0
        self.retry_pending()
        for fd in ready:
            link = fds[fd]
            for msg in link.read():
                if self.handle(link, msg):
                    n_sp += 1
                    if self.settings.clock == "lockstep":
                        if self._late_answer(msg):
                            self.counters["late_setpoints"] += 1
                        else:
                            self.step()
        return n_sp

    def _late_answer(self, msg) -> bool:
        """A setpoint stamped (``time_usec`` / ``time_boot_ms``) with the time of a state older
        than the plant's, within the last LATE_ANSWER_MS: an answer to a state the plant has left
        (it stepped on its own in the lockstep fallback, or on the client's own step that stopped
        waiting for that state's telemetry). It is the held command from now on, but steps
        nothing: one step per state.
        Unstamped setpoints (0) and stamps on another clock step the plant as they come."""
        stamp_ms = msg.time_usec // 1000 if msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET" else msg.time_boot_ms
        now_ms = self.now_us // 1000
        return 0 < stamp_ms and now_ms - LATE_ANSWER_MS <= stamp_ms < now_ms

    def run(self, duration_s: float | None = None) -> None:
        """Serve until :meth:`stop` (or ``duration_s`` of wall time)."""
        t_end = None if duration_s is None else time.monotonic() + duration_s
        log.info("simulator running: clock=%s dt=%.3f s seed=%d links=%s", self.settings.clock, self.dt,
                 self.seed, [f"{l.name}={l.spec}" for l in self.links])
        self.emit()
        if self.settings.clock == "realtime":
            self._run_realtime(t_end)
        else:
            self._run_lockstep(t_end)
        log.info("simulator stopped: %s", self.stats())
        summary = self.security_summary()
        if summary:
            log.warning("simulator stopped; %s", summary)

    def _run_lockstep(self, t_end) -> None:
        fallback = self.settings.lockstep_fallback_s
        last_sp = time.monotonic()
        next_tick = None
        while not self._stop.is_set() and (t_end is None or time.monotonic() < t_end):
            now = time.monotonic()
            if next_tick is None and now - last_sp >= fallback:
                next_tick = now
            timeout = 0.05 if next_tick is None else next_tick - now
            if next_tick is None:
                timeout = min(timeout, last_sp + fallback - now)
            if self.poll(timeout) > 0:
                last_sp = time.monotonic()
                next_tick = None
                continue
            now = time.monotonic()
            if next_tick is not None and now >= next_tick:
                if self.vehicle.armed or not self._on_ground():
                    self.step()
                else:
                    self.idle_tick()
                next_tick += self.dt
                if now - next_tick > 0.5:  # fell far behind (suspended): re-phase
                    next_tick = now + self.dt

    def _run_realtime(self, t_end) -> None:
        t0 = time.monotonic()
        k = 1
        while not self._stop.is_set() and (t_end is None or time.monotonic() < t_end):
            deadline = t0 + k * self.dt
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                # select() for input until just before the deadline, then spin the last bit.
                # A short spin keeps the task a "sleeper" for the scheduler: on a loaded machine a
                # long spin costs its time slice and makes the wake-up late.
                if remaining > SPIN_S:
                    self.poll(remaining - SPIN_S)
            late = time.monotonic() - deadline
            self.jitter_s.append(late)
            if len(self.jitter_s) > 200_000:
                del self.jitter_s[:100_000]
            self.step()
            k += 1
            if late > 0.5:  # suspended: re-phase rather than run a burst of steps
                t0, k = time.monotonic(), 1
