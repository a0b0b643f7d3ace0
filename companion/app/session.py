"""The live companion's I/O shell: the link, the fixed-rate loop, and the pure parts wired together.

One thread. Each control step is triggered by a new ATTITUDE sample (the autopilot's clock) or,
when none comes, by a wall-clock backstop; the step assembles the measurement (fresh rows only),
runs the pure :class:`~companion.core.pipeline.FTCPipeline` with the time budget the period leaves,
sends the setpoint and logs the row. What to do next is decided by pure code: the flight sequence
by :mod:`companion.app.sequence`, the failsafes by :mod:`companion.app.failsafe`; the rows are fused
by :mod:`companion.app.fusion`, the reports to the ground made by :mod:`companion.app.reports`, the
logs, statistics and summary kept by :mod:`companion.app.recorder`.

Clocks (``--clock``):
- ``realtime``: a step at most every period on the wall clock: on the ATTITUDE that arrives at
  least half a period after the last step, or at the backstop (1.2 periods) without one. The NMPC
  budget is the period minus the time already used minus ``deadline.margin_ms``.
- ``lockstep``: the simulator advances one dt per setpoint, so a step runs as soon as the
  ATTITUDE of the new state arrives (and the LOCAL_POSITION_NED of the same instant, when one is
  due), answering the newest state only; the backstop is 20 ms of wall time (a step without new
  telemetry, whose setpoint answers the next state: a simulator that sends no ATTITUDE for a step
  still moves on). Each state is answered once: its telemetry, when it comes after the backstop
  answered it, is fused but not answered again, and each setpoint carries the time of the state it
  answers, so the simulator steps once per state. The NMPC runs without a wall-clock budget
  (bounded by its evaluation limit), as the in-process flights do, so a lockstep flight is
  reproducible.
- ``auto``: probe during the idle stream: lockstep when every setpoint is answered by an ATTITUDE
  exactly one dt later within 5 ms.

Flight sequence: idle setpoints (``prestream_s``) -> OFFBOARD -> arm -> takeoff, settle, mission,
landing by the NMPC along :class:`~companion.app.plan.FlightPlan` -> motors idle -> disarm.
"""
from __future__ import annotations

import gc
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.app import failsafe
from companion.app.commands import CMD_ARM, CMD_SET_INTERVAL, CMD_SET_MODE, Command, result_name
from companion.app.fusion import NAN_Y, fuse, next_row_ready_ms
from companion.app.link import Link
from companion.app.logs import PHASE_CODES
from companion.app.outputs import make_output
from companion.app.plan import FlightPlan
from companion.app.recorder import Recorder
from companion.app.reports import Reporter
from companion.app.sequence import (ACCEPTED, FLIGHT_PHASES, Act, End, Inputs, Phase, advance, autoland,
                                    touched_down)
from companion.app.settings import STREAM_IDS, CompanionConfig, busy_rest_s
from companion.app.telemetry import POS_ROWS, AutopilotState, MeasurementAssembler, RoundTrips
from companion.app.warmup import process_age_s, warm_up
from companion.assemble import detector_for, offset_free
from companion.base.config import dump, load, NMPCConfig, ScenarioConfig
from companion.base.px4 import AutoSub, Main
from companion.base.security import Allowlist, LinkPolicy, load_key
from companion.core import jit
from companion.core.estimation import make_estimator
from companion.core.model import POS_IDX, PSI, PZ, VEL_IDX, VZ, Model
from companion.core.nmpc import NMPC
from companion.core.pipeline import FTCPipeline, RotorLossPolicy
from companion.core.trajectories import HoldThenLand, make_trajectory

log = logging.getLogger("companion.app")

LOCKSTEP_WAIT_S = 0.02
# The preparation of the next step is made this long before the next ATTITUDE can be expected
# (the fastest 5 % of the arrival intervals): a core that idled since the last step has lost its
# caches by then (on a VM host, or a board with other work on it), and the step would find them
# cold (measured in-process, the step after an 8.5 ms sleep: 0.83-1.05 ms with the preparation
# made at once, 0.59-0.75 ms with it made 0.2 ms before the step; live, 0.6 ms ahead of the
# fastest arrivals left 1 % of the steps unprepared: docs/performance.md)
PREPARE_LEAD_S = 0.0006
SEV = mavlink
MODE_FLAGS = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # DO_SET_MODE param 1: PX4 reads param 2, 3
LAND_FLAGS = MODE_FLAGS | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
FAULTS_HELD_S = 1e9  # motor faults held "for good" (--output rates): longer than any flight


def estimator_overrides(plant: str, output: str, dt: float) -> dict:
    """The estimator settings for a flight on ``plant`` (the scenario's ``plant.preset``) with
    ``output``: none on ``paper``; on a rotor-level plant the offset-free estimator
    (:func:`companion.assemble.offset_free`) with the motor faults held, while only the
    disturbance adapts, for the first second (the spin-up and lift-off transient is not a motor
    fault; measured with the realistic demo: without the hold the estimates left [0, 1] within
    0.1 s of takeoff and the vehicle tipped past 70 deg at 1.2 s; with it 0.380 m) and, with
    ``--output rates``, for good: the autopilot allocates, so the companion does not know each
    motor's thrust and the adaptive law estimates the disturbance alone."""
    if plant == "paper":
        return {}
    over = offset_free(plant, dt)
    warm = FAULTS_HELD_S if output == "rates" else max(over["disturbance"].get("fault_warmup_s", 0.0), 1.0)
    over["disturbance"] = {**over["disturbance"], "fault_warmup_s": warm}
    return over


def controller_for_output(ctrl: NMPCConfig, output: str) -> NMPCConfig:
    """The NMPC settings for ``output``: with ``rates`` the autopilot's rate loop steers the
    attitude, so the single held move flies throughout (``horizon_nc_lagging`` is the moves that
    steer it through the motor lag when the companion commands the motors; against PX4 SITL with
    rates their livelier plan made the onset isolator name a healthy rotor lost,
    docs/estimation.md)."""
    if output == "rates" and ctrl.horizon_nc_lagging != ctrl.horizon_nc:
        return ctrl.model_copy(update={"horizon_nc_lagging": ctrl.horizon_nc})
    return ctrl


class Companion:
    """One live flight: ``Companion(cfg, scenario, out_dir).run()`` -> :class:`End`; the summary
    in ``result`` (and ``summary.json``)."""

    def __init__(self, cfg: CompanionConfig, scenario: ScenarioConfig, out_dir, *,
                 controller: NMPCConfig | None = None, transport=None, kernels: dict | None = None):
        t_init = round(process_age_s(), 3)  # imports and configs done: what follows builds (and, with a
        # cold numba cache, compiles) the model, NMPC, estimator and detector
        self.cfg = cfg
        self.scn = scenario
        sec = cfg.security
        key = load_key(file=sec.signing_key_file, env=sec.signing_key_env)  # SigningKeyError: before any I/O
        self.policy = LinkPolicy(key, Allowlist.parse(sec.allow or [f"{cfg.target.sysid}:{cfg.target.compid}"]),
                                 name="autopilot", logger=log)
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        vehicle = load("vehicle", scenario.vehicle)
        self.model = Model.from_config(vehicle)
        self.ctrl = controller_for_output(controller or load("controller", scenario.controller), cfg.output)
        self.nmpc = NMPC(self.model, self.ctrl)
        self.est_kind = cfg.rates.estimator if cfg.output == "rates" else cfg.estimator
        over = estimator_overrides(scenario.plant.preset, cfg.output, self.model.dt)
        self.est_cfg = load("estimator", kind=self.est_kind, **over)
        est = make_estimator(self.model, self.est_cfg)
        self.t = -math.inf  # flight time [s] (autopilot clock since the takeoff started)
        self.est = est
        self.mission = make_trajectory(scenario.reference)
        self.duration = cfg.sequence.duration_s or scenario.duration_s
        self.pipe = FTCPipeline(self.model, self.nmpc, self.mission, est, detector_for(cfg.anomaly),
                                r_nominal=np.array(self.est_cfg.r_diag))
        self.transport = transport
        self.n = self.model.n_motors
        self.period = cfg.period_s
        self.ap = AutopilotState()
        self.meas = MeasurementAssembler(max_skew=cfg.telemetry.clock_rate_tolerance)
        self.rec = Recorder(self.out, self.n, self.period, est, cfg.log)
        self.health = self.rec.health  # the estimator's covariance checks (its estimator may be swapped)
        self.link: Link | None = None
        self.out_enc = None
        self.clock = cfg.clock
        # the autopilot clock follows the wall only in real time (a lockstep clock runs at any pace)
        self.meas.clock_check = self.clock == "realtime"
        self.phase = Phase.CONNECT
        self.t0_ms = None
        self.ap_ms = 0.0
        self.plan: FlightPlan | None = None
        self.last_send = -math.inf
        self._answered_ms = -1  # lockstep: the newest state a flight setpoint answered (its stamp)
        self.n_wait_polls = 0  # link polls while waiting for a step's trigger (busy_wait: thousands a step)
        self._cpu0: tuple[float, float] | None = None  # (wall, process CPU) at the loop's start
        self.fifo = False  # SCHED_FIFO granted (rt_priority)
        self._busy_rest_s = 0.0  # busy_wait: the sleep after each step before polling without one
        self.last_tick = None
        self.last_u = self.model.hover_thrust()
        self.hold_u = None
        self.signal_received: int | None = None
        self.unsigned_heartbeats = 0
        self._hb_kind = None  # (MAV_TYPE, MAV_AUTOPILOT) of the autopilot's first heartbeat
        self.first_setpoint_boot_ms = None
        self.reports = Reporter(None, self.event, cfg, self.n)  # its link once connected
        self._last_hb = -math.inf
        self.rtt = RoundTrips()  # the link's one-way delay from TIMESYNC round trips (real time)
        self._last_ts = -math.inf
        self._landed_since = None
        self._ground_z = 0.0
        self._hold_since = None
        self._cmd: Command | None = None
        self._offboard_unready_at = None
        self._takeover_at: float | None = None
        self._prestream_until: float | None = None
        self._waiting_ready = False
        self._t_connect = time.monotonic()
        self._end_after_ack: End | None = None
        self._theta_good = np.zeros(self.n)
        # a flight step's setpoint went out: until the next step, its preparation is made and (in
        # real time) the rows that become ready are fused (_fuse_between), their newest channels kept
        # for the next step's log row
        self._between_steps = False
        self._prep_due = False
        self._y_between = NAN_Y.copy()
        self._fused_positions: list[tuple[float, np.ndarray]] = []  # this step's, scored after the setpoint
        self._proj = np.linalg.pinv(self.model.A) @ self.model.A
        self.startup: dict[str, float] = {"init_s": t_init, "constructed_s": round(process_age_s(), 3)}
        # which kernels fly (companion.app.aot.select: the ahead-of-time module, or numba's, and why)
        self._kernels = dict(kernels) if kernels else {"kernels": jit.mode()}

    # ------------------------------------------------------------------ reporting
    def event(self, kind: str, text: str | None = None, severity: int | None = None, **fields) -> None:
        ev = self.rec.events.write(kind, phase=self.phase, t=None if not math.isfinite(self.t) else round(self.t, 3),
                                   boot_ms=self.ap_ms, text=text, **fields)
        (log.warning if severity is not None and severity <= SEV.MAV_SEVERITY_WARNING else log.info)(
            "%s%s", kind, f": {text}" if text else "")
        if severity is not None and text and self.link is not None:
            self.link.statustext(f"FTC: {text}", severity)
            self.rec.count("statustexts")
        return ev

    def _on_heartbeat(self, hb) -> None:
        if self.link.signing and not hb.signed:
            # accepted on the link (as PX4 does) but an unsigned heartbeat may not tell us the
            # autopilot's mode or arming state: that would let anyone fake a takeover or a disarm
            self.unsigned_heartbeats += 1
            return
        first = self._hb_kind
        if first is not None and (hb.type, hb.autopilot) != first:
            # a vehicle does not change its MAV_TYPE or autopilot: corrupted or forged
            self.rec.count("heartbeats_mismatched")
            return
        self.ap.on_heartbeat(hb, time.monotonic())

    def _on_signal(self, signum, frame) -> None:
        self.signal_received = signum

    # ------------------------------------------------------------------ connection
    def _connect(self) -> End | None:
        cfg = self.cfg
        self.link = Link(cfg.connect, cfg.sysid, cfg.compid, transport=self.transport,
                         tlog_path=self.out / "link.tlog", policy=self.policy, greet=cfg.greet)
        self.reports.link = self.link
        key = self.policy.key
        self.event("connecting", f"{cfg.connect}", signing=self.policy.signing,
                   key_fingerprint=key.fingerprint if key is not None else None, allow=str(self.policy.allowlist),
                   startup=dict(self.startup), kernels=dict(self._kernels))
        tgt = (cfg.target.sysid, cfg.target.compid)
        self._t_connect = time.monotonic()
        t_end = time.monotonic() + cfg.heartbeat_timeout_s
        hb = None
        while hb is None and time.monotonic() < t_end:
            self.link.heartbeat(SEV.MAV_STATE_STANDBY)
            hb = self.link.wait_heartbeat(min(1.0, max(0.0, t_end - time.monotonic())), *tgt)
            if self.signal_received:
                return End.INTERRUPTED
        if hb is None:
            self.event("no_heartbeat", f"no HEARTBEAT from system {tgt[0]} component {tgt[1]} on {cfg.connect} "
                       f"within {cfg.heartbeat_timeout_s:.0f} s: is the autopilot running and the "
                       "connection string right (PX4 SITL onboard link: udpin:0.0.0.0:14540)?")
            return End.NO_HEARTBEAT
        self.link.accept = tgt
        now = time.monotonic
        self.link.on("HEARTBEAT", self._on_heartbeat)
        self.link.on("EXTENDED_SYS_STATE", self.ap.on_ext)
        self.link.on("SYS_STATUS", self.ap.on_sys_status)
        self.link.on("STATUSTEXT", self._on_statustext)
        self.link.on("COMMAND_ACK", lambda m: self.ap.on_ack(m, now()))
        self.link.on("ATTITUDE", lambda m: self.meas.on_attitude(m, self.link.rx_time))
        self.link.on("LOCAL_POSITION_NED", lambda m: self.meas.on_position(m, self.link.rx_time))
        self.link.on("TIMESYNC", self._on_timesync)
        self.ap.on_heartbeat(hb, now())
        self._hb_kind = (hb.type, hb.autopilot)
        self._startup_mark("heartbeat_s")
        self.event("heartbeat", f"autopilot {tgt[0]}/{tgt[1]} type {hb.type} autopilot {hb.autopilot} mode {self.ap.mode}")
        self.out_enc = make_output(cfg.output, self.link, tgt, cfg.thrust_curve, self.n)
        if cfg.output == "rates":
            self.out_enc.lead = cfg.rates.lead
        return self._request_streams()

    def _on_statustext(self, m) -> None:
        self.ap.on_statustext(m)
        self.rec.events.write("autopilot_text", phase=self.phase, boot_ms=self.ap_ms, severity=int(m.severity),
                              text=str(m.text))

    def _wait(self, timeout: float) -> None:
        """Poll the link for ``timeout`` s, keeping our heartbeat going (PX4 reports the onboard
        controller lost without it)."""
        t_end = time.monotonic() + timeout
        while True:
            self._heartbeat()
            left = t_end - time.monotonic()
            if left <= 0:
                return
            self.link.poll(min(left, 0.02))

    def _booting(self) -> bool:
        hb = self.ap.heartbeat
        return hb is not None and hb.system_status in (mavlink.MAV_STATE_UNINIT, mavlink.MAV_STATE_BOOT)

    def _ready_wait_s(self) -> float:
        """Seconds since the wait for the autopilot to become ready to arm began (0 while it is
        ready; PX4 reports UNINIT until its pre-flight checks pass, and in OFFBOARD until a
        setpoint it acts on arrives). Says when the wait begins and when it ends."""
        if self.ap.ready:
            if self._waiting_ready:
                self.event("ready", f"autopilot ready to arm after {time.monotonic() - self._t_connect:.1f} s")
                self._waiting_ready = False
            return 0.0
        now = time.monotonic()
        if not self._waiting_ready:
            self._waiting_ready = now
            self.event("waiting_ready", f"autopilot not ready to arm yet ({self.ap.mode}, {self.ap.why_not_ready()}): "
                       f"waiting up to {self.cfg.ready_timeout_s:.0f} s")
        return now - self._waiting_ready

    def _request_streams(self) -> End | None:
        cfg = self.cfg
        tgt = (cfg.target.sysid, cfg.target.compid)
        for name, hz in cfg.streams_hz.items():
            iv = 0.0 if hz == 0 else (-1.0 if hz < 0 else 1e6 / hz)
            c = Command(self.link, tgt, self.ap, CMD_SET_INTERVAL, [STREAM_IDS[name], iv], cfg.command_timeout_s, 2)
            t_end = time.monotonic() + cfg.command_timeout_s * 4
            while c.poll() is None and time.monotonic() < t_end:
                self.link.poll(0.01)
            if c.result != ACCEPTED:
                self.event("stream_request", f"SET_MESSAGE_INTERVAL {name} {hz} Hz not accepted "
                           f"({result_name(c.result)})",
                           severity=SEV.MAV_SEVERITY_WARNING if name in ("ATTITUDE", "LOCAL_POSITION_NED") else None)
        # check what arrives over one second (at least one sample of each within the timeout)
        counts = {"ATTITUDE": 0, "LOCAL_POSITION_NED": 0}

        def count(m):
            if m.get_type() in counts:
                counts[m.get_type()] += 1

        self.link.on_any(count)
        t0 = time.monotonic()
        t_end = t0 + cfg.streams_timeout_s
        said = False
        while min(counts.values()) == 0:
            self._wait(0.02)
            now = time.monotonic()
            if now >= t_end and self._booting() and now < self._t_connect + cfg.ready_timeout_s:
                # PX4 streams ATTITUDE only once its estimator has settled (about 35 s after boot
                # in SITL); a booting autopilot is given ready_timeout_s
                if not said:
                    missing = [k for k, v in counts.items() if v == 0]
                    self.event("waiting_streams", f"no {', '.join(missing)} yet, autopilot booting "
                               f"({self.ap.why_not_ready()}): waiting up to {cfg.ready_timeout_s:.0f} s")
                    said = True
                continue
            if now >= t_end or self.signal_received:
                break
        if min(counts.values()) == 0:
            self.link.any_handlers.remove(count)
            dt = time.monotonic() - t0
            rates = {k: v / dt for k, v in counts.items()}
            missing = [k for k, v in counts.items() if v == 0]
            self.event("streams_missing", f"no {', '.join(missing)} within {dt:.0f} s "
                       f"({self.ap.why_not_ready()})", rates=rates, severity=SEV.MAV_SEVERITY_ERROR)
            return End.STREAMS_MISSING
        # the rates over streams_check_s once everything arrives
        for k in counts:
            counts[k] = 0
        t1 = time.monotonic()
        self._wait(cfg.streams_check_s)
        self.link.any_handlers.remove(count)
        dt = time.monotonic() - t1
        rates = {k: v / dt for k, v in counts.items()}
        for k, r in rates.items():
            want = cfg.streams_hz.get(k, 0)
            if want > 0 and r < cfg.stream_min_fraction * want:
                self.event("stream_slow", f"{k} at {r:.0f} Hz, asked {want:.0f} Hz", rates=rates,
                           severity=SEV.MAV_SEVERITY_WARNING)
        self._startup_mark("streams_s")
        self.event("streams", "telemetry arriving", rates={k: round(v, 1) for k, v in rates.items()})
        return None

    # ------------------------------------------------------------------ timing
    def _pos_interval_ms(self) -> float:
        hz = self.cfg.streams_hz.get("LOCAL_POSITION_NED", 30.0)
        return 1000.0 / (hz if hz > 0 else 30.0)

    def _wait_trigger(self) -> str:
        lock = self.clock == "lockstep"
        now = time.monotonic()
        if lock:
            earliest = 0.0
            base = max(self.last_send, self.last_tick if self.last_tick is not None else -math.inf)
            deadline = (base if math.isfinite(base) else now) + LOCKSTEP_WAIT_S
        else:
            base = self.last_tick if self.last_tick is not None else now - self.period
            earliest = base + 0.5 * self.period
            deadline = base + 1.2 * self.period
        # the last step's log rows are written here, between steps, not inside one
        self.rec.sig.drain()
        self._y_between = NAN_Y.copy()  # the newest channels of the rows fused from here to the next step
        between, self._between_steps = self._between_steps, False
        # then the next step's work that needs no telemetry (FTCPipeline.prepare): out of the
        # time from the ATTITUDE to the setpoint, the same commands; in real time made just before
        # the next ATTITUDE can come (PREPARE_LEAD_S), at once until its arrivals are known
        self._prep_due = between
        prep_at = -math.inf
        gap = self.meas.attitude_gap_low_s() if between and not lock else None
        if gap is not None and self.meas.att_rx is not None:
            prep_at = self.meas.att_rx + gap - PREPARE_LEAD_S
        fuse_early = between and not lock
        busy = self.cfg.busy_wait
        rest_until = time.monotonic() + self._busy_rest_s
        while True:
            now = time.monotonic()
            if self._prep_due and now >= prep_at and not self.meas.new_attitude:
                self.pipe.prepare()
                self._prep_due = False
                now = time.monotonic()
            if self.meas.new_attitude and now >= earliest:
                if lock:
                    # the newest state only: a simulator that stepped on its own while this
                    # process was late (its lockstep fallback) sent several; answering each would
                    # answer states it has left
                    for _ in range(8):
                        if not self.link.poll(0.0):
                            break
                    t_end = now + 0.01
                    while self.meas.pos_pending(self._pos_interval_ms()) and time.monotonic() < t_end:
                        self.link.poll(0.0005)
                return "attitude"
            if now >= deadline:
                return "timeout"
            wait = (earliest - now) if self.meas.new_attitude else (deadline - now)
            if fuse_early:
                wait = min(wait, self._fuse_between(now))
            if self._prep_due:
                wait = min(wait, prep_at - now)
            if busy:  # after its rest, no sleep: the core is not handed back to the host (or the OS)
                # while the loop waits, and the step finds its caches as it left them (docs/performance.md)
                self.link.poll(0.0 if now >= rest_until else max(0.0, min(wait, rest_until - now)))
            else:
                self.link.poll(max(0.0, min(wait, 0.05)))
            self.n_wait_polls += 1

    def _fuse_between(self, now: float) -> float:
        """Between flight steps, in real time: fuse the rows that are ready now, so that the next
        step fuses only its own row. A row without a sample that is due (PX4's position at 50 Hz
        under a 100 Hz loop: every other row) waits the fusion lag for it, a few milliseconds, and
        the step after it would otherwise fuse it with its own row, twice the estimator's work
        between the ATTITUDE and the setpoint. The rule is the same (a row is fused once complete or
        older than the lag), applied when the row becomes ready instead of at the next step. The
        next step is then prepared again. Returns the seconds until the oldest row left is ready."""
        ap = self.meas.ap_now_ms(now)
        if ap is None or self.t0_ms is None:
            return math.inf
        tel, t_est = self.cfg.telemetry, self.pipe.t_est
        fuse(self.meas, self.pipe, self.clock, tel, ap, self.t0_ms, self._keep_position, step=False, y=self._y_between)
        if self.pipe.t_est != t_est:
            self._prep_due = True
        return next_row_ready_ms(self.meas, self.clock, tel, ap) / 1000.0

    def _advance_clock(self, trigger: str) -> None:
        if trigger == "attitude" and self.meas.att is not None:
            self.ap_ms = float(self.meas.att.time_boot_ms)
        elif self.clock == "lockstep" or self.meas.latest_ms is None:
            self.ap_ms += self.period * 1000.0
        else:  # realtime: the autopilot's clock runs with the wall
            rx = max(r for r in (self.meas.att_rx, self.meas.pos_rx) if r is not None)
            self.ap_ms = max(self.ap_ms, self.meas.latest_ms + (time.monotonic() - rx) * 1000.0)
        if self.clock != "lockstep" and trigger == "attitude":
            # the least-delayed samples give the clock; a late ATTITUDE does not set it back
            est = self.meas.ap_now_ms(time.monotonic())
            if est is not None:
                self.ap_ms = max(self.ap_ms, est)
        if self.t0_ms is not None:
            self.t = (self.ap_ms - self.t0_ms) / 1000.0

    def _probe_clock(self) -> None:
        """``auto``: lockstep when each setpoint is answered within 5 ms by an ATTITUDE one dt later."""
        hits = 0
        for _ in range(8):
            self.link.poll(0.0)
            self.meas.take()
            before = self.meas.att.time_boot_ms if self.meas.att else -1
            self._send_idle()
            t_end = time.monotonic() + 0.005
            while not self.meas.new_attitude and time.monotonic() < t_end:
                self.link.poll(0.0005)
            a = self.meas.att
            if self.meas.new_attitude and a is not None and abs(a.time_boot_ms - before - self.period * 1000) < 0.5:
                hits += 1
            time.sleep(0.002)
        self.clock = "lockstep" if hits == 8 else "realtime"
        self.meas.clock_check = self.clock == "realtime"
        self.event("clock", f"clock {self.clock} (probe {hits}/8)")

    # ------------------------------------------------------------------ outputs
    def _send_idle(self) -> None:
        if self.first_setpoint_boot_ms is None:
            self.first_setpoint_boot_ms = self.meas.latest_ms
        self.out_enc.idle(self.cfg.sequence.idle_control)
        self.last_send = time.monotonic()
        self.rec.count("setpoints")

    def _send(self, u, predicted=None, x_now=None) -> None:
        """A flight setpoint. In lockstep it carries the autopilot time of the state it answers
        (the step's clock), so the simulator steps once per state whatever reaches it late
        (:mod:`companion.app.outputs`)."""
        if self.first_setpoint_boot_ms is None:
            self.first_setpoint_boot_ms = self.meas.latest_ms
        stamp_ms = int(self.ap_ms) & 0xFFFFFFFF if self.clock == "lockstep" else 0
        self.out_enc.send(u, predicted, x_now, stamp_ms)
        self._answered_ms = max(self._answered_ms, stamp_ms)
        self.last_send = time.monotonic()
        self.rec.count("setpoints")

    def _book_late(self, planned: float, delay: float) -> None:
        """Real time: a setpoint written more than half a period after the time its command was
        planned for (the step overran, or the process was stopped between its telemetry and its
        setpoint) acts from when it was written, and the pipeline is told so
        (:meth:`~companion.core.pipeline.FTCPipeline.command_acts_from`): until then the autopilot
        held the command before it. Counted in ``setpoints_written_late``."""
        ap = self.meas.ap_now_ms(self.last_send)
        if ap is None or self.t0_ms is None:
            return
        acts = (ap - self.t0_ms) / 1000.0 + delay
        if acts > planned + 0.5 * self.period and self.pipe.command_acts_from(acts):
            self.rec.count("setpoints_written_late")

    def _on_timesync(self, m) -> None:
        if self.rtt.on_timesync(int(m.tc1), int(m.ts1), self.link.rx_time):
            self.meas.link_delay_ms = self.rtt.one_way_ms

    def _timesync(self) -> None:
        """A TIMESYNC request at ``telemetry.timesync_hz``, in real time only (a lockstep
        autopilot answers when it steps, not when the request arrives)."""
        hz = self.cfg.telemetry.timesync_hz
        now = time.monotonic()
        if hz > 0 and self.clock == "realtime" and now - self._last_ts >= 1.0 / hz:
            self.link.send(self.link.mav.timesync_encode(0, self.rtt.request(now)))
            self._last_ts = now

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._last_hb >= 1.0:
            self.link.heartbeat(SEV.MAV_STATE_CRITICAL if self.phase in (Phase.HOLD, Phase.AUTOLAND) else SEV.MAV_STATE_ACTIVE)
            self._last_hb = now

    # ------------------------------------------------------------------ run
    def _realtime_priority(self) -> None:
        """CPU pinning (``cpus``) and SCHED_FIFO (``rt_priority``) where the OS allows them; what
        was refused is said, and the flight goes on at normal priority (docs/performance.md)."""
        cpus = self.cfg.cpus
        if cpus:
            try:
                os.sched_setaffinity(0, set(cpus))
                self.event("affinity", f"pinned to CPU {','.join(map(str, sorted(cpus)))}")
            except (OSError, AttributeError, ValueError) as err:
                self.event("affinity", f"pinning to CPU {cpus} refused ({err}): running on any core",
                           severity=SEV.MAV_SEVERITY_WARNING)
        prio = self.cfg.rt_priority
        if prio <= 0:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            self.fifo = True
            self.event("priority", f"SCHED_FIFO priority {prio}")
        except (OSError, AttributeError) as err:
            self.event("priority", f"SCHED_FIFO priority {prio} refused ({err}): normal priority "
                       "(needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least the priority; docs/performance.md)",
                       severity=SEV.MAV_SEVERITY_WARNING)

    def _warm_up(self) -> None:
        """Every kernel of a live step compiled (or loaded from numba's cache) before connecting,
        on throwaway objects: no control period pays for it. Start-up figures go to the events and
        ``summary.json: startup`` (seconds since the process started)."""
        t_warm = warm_up(self.model, self.ctrl, self.est_kind, self.cfg.anomaly, self.pipe.r_nominal)
        self.startup["warmup_s"] = round(t_warm, 3)
        self._startup_mark("kernels_ready_s")
        self.startup["kernels"] = jit.mode()
        self.startup["numba_loaded"] = "numba" in sys.modules  # what the kernels cost in memory (docs/performance.md)
        log.info("kernels: %s", "ahead-of-time module" if jit.mode() == "aot" else
                 f"numba's ({self._kernels.get('why', 'JIT')})")
        log.info("compiled kernels ready %.2f s after start (warm-up %.2f s)", self.startup["kernels_ready_s"], t_warm)

    def _startup_mark(self, name: str) -> None:
        if name not in self.startup:
            self.startup[name] = round(process_age_s(), 3)

    def run(self) -> End:
        self._warm_up()  # before SCHED_FIFO: a cold cache's compilation must not starve the core
        self._realtime_priority()
        # The objects made so far (modules, configs, numba's types: ~140 000) live for the whole
        # run; frozen, the cyclic garbage collector no longer walks them (measured: a full
        # collection 101 ms, a generation-1 one 0.47 ms, both ~0 after the freeze). Unfrozen at the end.
        gc.collect()
        gc.freeze()
        old = {}
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                old[s] = signal.signal(s, self._on_signal)
        end = End.ERROR
        try:
            end = self._connect() or self._loop()
        except Exception as err:  # noqa: BLE001 - report, stop sending, keep the logs
            log.exception("companion stopped by an error")
            self.event("error", f"internal error: {err!r}", severity=SEV.MAV_SEVERITY_CRITICAL)
            end = End.ERROR
        finally:
            self._finish(end)
            for s, h in old.items():
                signal.signal(s, h)
            gc.unfreeze()
        return end

    def _loop(self) -> End:
        cfg = self.cfg
        self._cpu0 = (time.monotonic(), time.process_time())
        self._busy_rest_s = busy_rest_s(cfg, self.fifo)
        if cfg.busy_wait:
            self.event("busy_wait", f"polling the link between steps without sleeping, {self._busy_rest_s * 1e3:g} ms "
                       "after each step: this process takes most of a core"
                       + ("" if cfg.cpus else " (not pinned: --pin gives it one of its own)"),
                       rest_ms=self._busy_rest_s * 1e3, pinned=bool(cfg.cpus))
        if self.clock == "auto":
            self._probe_clock()
        if self.clock == "realtime" and self.pipe.isolator is not None:
            self._isolation_off_grid()
        self.event("sequence", f"streaming idle setpoints ({cfg.output}, clock {self.clock})")
        self.phase = Phase.PRESTREAM
        self._prestream_until = None
        while True:
            trig = self._wait_trigger()
            tick_start = time.monotonic()
            self.last_tick = tick_start
            self._advance_clock(trig)
            # --- checks valid in every phase
            if self.signal_received is not None:
                return self._interrupted()
            if failsafe.link_lost(tick_start, self.link.last_rx, cfg.failsafe):
                self.phase = Phase.LINK_LOST
                self.event("link_lost", f"nothing received for {cfg.failsafe.link_lost_s:.1f} s: stopped sending; "
                           "the autopilot's offboard-loss failsafe (COM_OF_LOSS_T) takes over",
                           severity=SEV.MAV_SEVERITY_CRITICAL)
                return End.LINK_LOST
            self.meas.new_attitude = False  # this tick consumes the trigger, whatever the phase
            if self.phase in FLIGHT_PHASES:
                end = self._fly_tick(trig, tick_start)
            elif self.phase is Phase.AUTOLAND:
                end = self._autoland_tick()
            else:
                end = self._sequence_tick()
            if end is not None:
                return end
            # the heartbeat (1 Hz) and the TIMESYNC request (telemetry.timesync_hz) go out after the
            # step's setpoint, not before it: each is a frame written, and a TIMESYNC request took
            # 150 us (line_profiler) of every tenth step (it does not show in the latency's p99,
            # which the solve's and the fusion's own spread set: docs/performance.md)
            self._heartbeat()
            self._timesync()

    def _isolation_off_grid(self) -> None:
        """Real time: onset isolation for stopped rotors only, the excitation burst off."""
        # The onset isolator fits rates sampled on the control grid; a real-time link's samples
        # are not (stamps 4-12 ms apart, late and lost ones), and there the fault estimate moves
        # with lost samples, which triggers the excitation burst. Measured on a healthy 6 s
        # lemniscate over a 10 % lossy link (+ 20 ms jitter): with both, 2.5-3.5x the clean
        # RMSE and, jittered, false isolations and the estimator failsafe; isolator off alone
        # 4.7x; both off 0.98x (1.33x), the earlier controller's figures.
        # A stopped rotor is another matter: its torque (0.5-0.7 N m at hover) is far beyond what
        # the off-grid samples fake, and without the isolator the adaptive law spreads it over
        # several motors (measured: rotor 4 stopped, rotors 3 and 4 declared lost, then a flip).
        # So the isolator stays, for stopped rotors only, its pair test over the single-rotor
        # test's window: over 16 off-grid steps it fitted a pair's pattern at a mission start
        # (PX4 HIL bench: pair 3+4 named 4 s after takeoff, and the flight held and landed).
        iso = self.pipe.isolator
        iso.cfg = iso.cfg.off_grid(self.pipe.stopped_theta)
        ex = self.pipe.excite.cfg
        self.pipe.excite.cfg = ex.model_copy(update={"burst_amplitude_n": ex.amplitude_n})
        self.event("isolation", "real-time clock: onset isolation for stopped rotors only, the excitation burst "
                   "off (the samples are off the control grid)")

    def _sequence_inputs(self) -> Inputs:
        """This step's view of the autopilot and the timers, for :func:`~companion.app.sequence.advance`."""
        ph, now, ap = self.phase, time.monotonic(), self.ap
        if ph is not Phase.ARM_WAIT:
            self.meas.take()
        if ph is not Phase.TAKEOVER:
            self._send_idle()
        ack = self._cmd.poll() if ph in (Phase.OFFBOARD_WAIT, Phase.ARM_WAIT, Phase.DISARM_WAIT) else None
        done = False
        waited = 0.0
        if ph is Phase.PRESTREAM:
            waited = self._ready_wait_s()
            if self._prestream_until is None:
                self._prestream_until = self.ap_ms + self.cfg.sequence.prestream_s * 1000
            else:
                done = self.ap_ms >= self._prestream_until
        state_known = False
        if ph is Phase.ARM_WAIT and ack == ACCEPTED and ap.armed:
            self.meas.take()
            state_known = self.meas.latest_state() is not None
        unready = None if self._offboard_unready_at is None else now - self._offboard_unready_at
        return Inputs(ack=ack, offboard=ap.offboard, armed=ap.armed, ready=ap.ready, prestream_done=done,
                      state_known=state_known, waited_ready_s=waited, connected_s=now - self._t_connect,
                      ready_timeout_s=self.cfg.ready_timeout_s, unready_s=unready,
                      takeover_s=now - self._takeover_at if self._takeover_at is not None else 0.0,
                      takeover_wait_s=self.cfg.failsafe.takeover_wait_s)

    def _sequence_tick(self) -> End | None:
        """One step of the pre- and post-flight sequence: the pure transition, then its action
        and its event."""
        cfg, ph = self.cfg, self.phase
        tgt = (cfg.target.sysid, cfg.target.compid)
        i = self._sequence_inputs()
        st = advance(ph, i)
        act, why = st.act, st.why
        if act is Act.HAND_BACK:
            what = {"offboard_unready": ("already in OFFBOARD" if ph is Phase.PRESTREAM else "in OFFBOARD")
                    + f" with our setpoints streaming, the autopilot reports {self.ap.why_not_ready()}",
                    "arm_refused_unready": f"COMPONENT_ARM_DISARM refused ({result_name(i.ack)}) in OFFBOARD, "
                                           f"{self.ap.why_not_ready()}"}[why]
            return self._setpoint_ignored(what)
        if st.end is End.NOT_READY:
            self.event("not_ready", f"not ready to arm {cfg.ready_timeout_s:.0f} s after connecting: "
                       f"{self.ap.why_not_ready()}", severity=SEV.MAV_SEVERITY_ERROR)
        elif st.end is End.OFFBOARD_REFUSED:
            self.event("offboard_refused", f"DO_SET_MODE OFFBOARD refused: {result_name(i.ack)} "
                       f"({self.ap.why_not_ready()})", severity=SEV.MAV_SEVERITY_ERROR, result=i.ack)
        elif st.end is End.ARM_REFUSED:
            self.event("arm_refused", f"COMPONENT_ARM_DISARM arm refused: {result_name(i.ack)} "
                       f"({self.ap.why_not_ready()})", severity=SEV.MAV_SEVERITY_ERROR, result=i.ack)
        elif st.end is End.COMPLETED:
            self.event("disarmed", "landed and disarmed", severity=SEV.MAV_SEVERITY_INFO)
        elif st.end is End.PILOT_TAKEOVER:
            if why == "disarmed":
                self.event("takeover_done", "vehicle disarmed after the takeover")
            else:
                self.event("takeover_timeout", "still armed after the takeover wait: exiting")
        if st.end is not None:
            return st.end
        if act is Act.COMMAND_OFFBOARD:
            self._startup_mark("ready_to_arm_s")
            self.event("ready_to_arm", f"ready to arm {self.startup['ready_to_arm_s']:.2f} s after start: "
                       "commanding OFFBOARD", startup=dict(self.startup))
            self._cmd = Command(self.link, tgt, self.ap, CMD_SET_MODE, [MODE_FLAGS, Main.OFFBOARD, 0],
                                cfg.command_timeout_s, cfg.command_retries)
        elif act is Act.COMMAND_ARM:
            self.event("offboard", "OFFBOARD engaged")
            self._cmd = Command(self.link, tgt, self.ap, CMD_ARM, [1], cfg.command_timeout_s, cfg.command_retries)
        elif act is Act.MARK_UNREADY:
            self._offboard_unready_at = time.monotonic()
        elif act is Act.RETRY_DISARM:
            self._cmd = Command(self.link, tgt, self.ap, CMD_ARM, [0], cfg.command_timeout_s, cfg.command_retries)
        elif act is Act.TAKEOVER:
            return self._takeover()
        elif act is Act.START_FLIGHT:
            self._start_flight(self.meas.latest_state())
            return None
        self.phase = st.phase
        return None

    # ------------------------------------------------------------------ flight
    def _start_flight(self, x0: np.ndarray) -> None:
        s = self.cfg.sequence
        # t = 0 at the autopilot time of the sample x0 comes from: the estimator's time grid
        self.t0_ms = float(self.meas.att.time_boot_ms) if self.meas.att is not None else self.ap_ms
        self.t = (self.ap_ms - self.t0_ms) / 1000.0
        self.meas.pos_interval_ms = self._pos_interval_ms()
        self.meas.grid_ms, self.meas.grid_t0_ms = self.period * 1000.0, self.t0_ms  # the estimator's time grid
        self.meas.drop_rows()
        self.plan = FlightPlan(self.mission, self.duration, x0[POS_IDX], float(x0[PSI]),
                               takeoff_speed_mps=s.takeoff_speed_mps, takeoff_min_s=s.takeoff_min_s,
                               settle_s=s.settle_s, land_speed_mps=s.land_speed_mps, land_below_m=s.land_below_m)
        self.pipe.trajectory = self.plan
        # a rotor declared lost: hold on the rotors left, then land as the plan would
        self.pipe.rotor_loss = RotorLossPolicy(hold=True, land_after_s=self.cfg.failsafe.rotor_loss_land_after_s,
                                               land_speed_mps=s.land_speed_mps, z_ground=self.plan.z_final)
        x0 = x0.copy()
        x0[VEL_IDX] = 0.0  # on the ground
        self._ground_z = float(x0[PZ])  # the autopilot's local frame need not start at the ground
        self.pipe.reset(x0, t=0.0)
        self.phase = Phase.FLYING
        self.event("takeoff", f"armed: taking off, mission {self.scn.name} {self.duration:.0f} s from "
                   f"t = {self.plan.t_mission:.1f} s, landing at {self.plan.t_land:.1f} s",
                   severity=SEV.MAV_SEVERITY_INFO, plan=dict(t_mission=self.plan.t_mission, t_land=self.plan.t_land,
                                                             t_end=self.plan.t_end))

    def _setpoint_ignored(self, why: str) -> End:
        msg = {"motors": "SET_ACTUATOR_CONTROL_TARGET", "rates": "SET_ATTITUDE_TARGET"}[self.cfg.output]
        self.event("setpoint_ignored", f"the autopilot does not act on {msg} (--output {self.cfg.output}): {why}. "
                   "Stock PX4 >= 1.14 ignores SET_ACTUATOR_CONTROL_TARGET: use --output rates",
                   severity=SEV.MAV_SEVERITY_ERROR)
        if self.ap.offboard:  # hand back: leave OFFBOARD for Hold, never fly on a dropped setpoint type
            self.link.command_long((self.cfg.target.sysid, self.cfg.target.compid), CMD_SET_MODE,
                                   MODE_FLAGS, Main.AUTO, AutoSub.LOITER)
        return End.SETPOINT_IGNORED

    def _takeover(self) -> End | None:
        self.phase = Phase.TAKEOVER
        self._takeover_at = time.monotonic()
        self.event("takeover", f"autopilot left OFFBOARD (now {self.ap.mode}): stopped commanding",
                   severity=SEV.MAV_SEVERITY_WARNING)
        return None

    def _command_land(self, why: End, u_hold, mode: str = "land") -> None:
        cfg = self.cfg
        self.hold_u = np.asarray(u_hold, float)
        sub = AutoSub.LAND if mode == "land" else AutoSub.LOITER
        self._cmd = Command(self.link, (cfg.target.sysid, cfg.target.compid), self.ap, CMD_SET_MODE,
                            [LAND_FLAGS, Main.AUTO, sub], cfg.command_timeout_s, cfg.command_retries)
        self._autoland_end = why
        self._autoland_acked = False
        self._autoland_at = time.monotonic()
        self.phase = Phase.AUTOLAND

    def _autoland_tick(self) -> End | None:
        self.meas.take()
        r = self._cmd.poll()
        d = autoland(r, self._autoland_acked, self.ap.offboard, self.ap.armed,
                     time.monotonic() - self._autoland_at, self._autoland_end)
        if d.acked:
            self._autoland_acked = True
            self.event("autopilot_mode", f"autopilot accepted {self.ap.mode if not self.ap.offboard else 'the mode change'}: "
                       "setpoints stopped")
        elif d.why == "refused":
            self.event("mode_refused", f"autopilot did not accept the mode change (result {r}): setpoints stopped",
                       severity=SEV.MAV_SEVERITY_CRITICAL)
        elif d.why == "landed":
            self.event("landed", "the autopilot landed and disarmed")
        if d.send_hold:
            self._send(self.hold_u)  # keep the vehicle commanded until the autopilot takes over
        return d.end

    def _interrupted(self) -> End:
        name = signal.Signals(self.signal_received).name
        fs = self.cfg.failsafe
        act = failsafe.on_signal(self.phase in FLIGHT_PHASES, self.ap.armed,
                                 self.phase in (Phase.TAKEOVER, Phase.AUTOLAND), fs)
        if act in (failsafe.OnSignal.LAND, failsafe.OnSignal.HOLD):
            self.event("signal", f"{name}: {'landing (AUTO.LAND)' if fs.on_signal == 'land' else 'handing back (AUTO.LOITER)'}",
                       severity=SEV.MAV_SEVERITY_WARNING)
            self._command_land(End.INTERRUPTED, self.last_u, fs.on_signal)
            self.signal_received = None
            t_end = time.monotonic() + 2.0
            while time.monotonic() < t_end:
                self.link.poll(0.005)
                if self._autoland_tick() is not None or self._autoland_acked:
                    break
            return End.INTERRUPTED
        self.event("signal", f"{name} before the flight: stopping", severity=SEV.MAV_SEVERITY_WARNING)
        if act is failsafe.OnSignal.DISARM:
            self.link.command_long((self.cfg.target.sysid, self.cfg.target.compid), CMD_ARM, 0)
        return End.INTERRUPTED

    def _fly_tick(self, trig: str, tick_start: float) -> End | None:
        cfg, fs = self.cfg, self.cfg.failsafe
        mode = failsafe.offboard_lost(self.ap.offboard, self.ap.armed)
        if mode is failsafe.InFlight.LEFT_OFFBOARD:
            return self._takeover()
        if mode is failsafe.InFlight.DISARMED:
            self.event("disarmed", "the autopilot disarmed during the flight", severity=SEV.MAV_SEVERITY_CRITICAL)
            return End.DISARMED
        att_age, pos_age = self.meas.ages_ms(self.ap_ms)
        stale = failsafe.stale(att_age, pos_age, fs)
        self.rec.count("ticks")
        if trig == "timeout":
            self.rec.count("timeout_ticks")
        if stale:
            if self.phase is not Phase.HOLD:
                self.phase = Phase.HOLD
                self._hold_since = self.ap_ms
                self.event("stale", f"telemetry stale (attitude {att_age:.0f} ms, position {pos_age:.0f} ms): "
                           f"holding the last command", severity=SEV.MAV_SEVERITY_WARNING)
            y = self._fuse()  # rows that do arrive are still fused (the estimator predicts the gap)
            self._send(self.last_u)
            self._log_row(y, None, tick_start, trig)
            if failsafe.hold_expired(self.ap_ms, self._hold_since, fs):
                self.event("failsafe_stale", f"telemetry stale for {fs.stale_s + fs.hold_s:.2f} s: commanding AUTO.LAND",
                           severity=SEV.MAV_SEVERITY_CRITICAL)
                self._command_land(End.FAILSAFE_STALE, self.last_u)
            return None
        if self.phase is Phase.HOLD:
            self.phase = Phase.FLYING
            self.event("telemetry_back", "telemetry fresh again: resuming", severity=SEV.MAV_SEVERITY_INFO)
        if trig == "attitude" and self.clock == "lockstep" and self.meas.att.time_boot_ms <= self._answered_ms:
            # A state answered already, by the step that stopped waiting for its telemetry (20 ms,
            # the backstop): fused, not answered twice. A lockstep plant advances one dt per
            # setpoint; a second answer stepped it once more, and every later command then acted
            # one dt after the time it was planned for, for the rest of the flight. Measured in
            # fuzzed lockstep hovers (forged frames had taken the reply address, and telemetry was
            # often late): a 2 rad/s roll limit cycle that outlived the flood, and the estimator
            # failsafe in 2 of 5 flights.
            # (The setpoints carry the state's time too, and sim-bridge steps on an answer to its
            # newest state only: docs/companion.md, "Clocks".)
            self._fuse()
            return None
        y = self._fuse()
        t = self.t
        if self.clock == "lockstep":
            budget = math.inf
        else:
            used = (time.monotonic() - tick_start) * 1000.0
            budget = max(0.5, self.period * 1000.0 - used - cfg.deadline.margin_ms)
        # plan for when the command takes effect: through the autopilot's rate loop (rates) or
        # its path to the outputs (motors)
        delay = (self.cfg.rates.delay_ms if self.cfg.output == "rates" else self.cfg.motors.delay_ms) / 1000.0
        out = self.pipe.command(t + delay, budget_ms=budget, alerts=False)  # (alerts: after the setpoint)
        res = out.result
        fallback = not res.usable
        # --- estimator health
        xh, th = out.x_hat, out.theta_hat
        why = failsafe.estimate_fault(xh, th, self.est is None or getattr(self.est, "healthy", True),
                                      self.meas.latest_position(), fs)
        if why is not None:
            u = self.nmpc.fallback(self._theta_good)
            self._send(u)
            self.rec.count("fallbacks")
            self._log_row(y, out, tick_start, trig, u_sent=u, fallback=True)
            self.event("failsafe_estimator", f"{why}: fallback hover trim, commanding AUTO.LAND",
                       severity=SEV.MAV_SEVERITY_CRITICAL)
            self._command_land(End.FAILSAFE_ESTIMATOR, u)
            return None
        u = out.u
        self._send(u, res.predicted, xh)
        if self.clock != "lockstep":
            self._book_late(t + delay, delay)
        out.alerts = self.pipe.alerts()
        self._theta_good = np.clip(th, 0.0, 0.99)  # a later step's fallback (after the setpoint is out)
        if self.cfg.output == "rates":
            # the autopilot allocates [T, tau] with its pseudo-inverse: the thrusts the motors get
            # are the projection of ours onto the allocation's row space (what the estimator is told)
            self.pipe.set_applied(np.clip(self._proj @ u, self.model.u_min, self.model.u_max))
        self.last_u = u
        self._between_steps = True
        if fallback:
            self.rec.count("fallbacks")
        self._log_row(y, out, tick_start, trig, u_sent=u, fallback=fallback)
        self.reports.step(self.ap_ms, out, y, self.pipe, self.t)
        return self._landing_check(y)

    def _fuse(self) -> np.ndarray:
        """Fuse the rows that are ready (:func:`~companion.app.fusion.fuse`), keeping their
        positions for the mission's score (:meth:`_score`, after the setpoint is out); returns the
        newest value of each channel (NaN where none)."""
        return fuse(self.meas, self.pipe, self.clock, self.cfg.telemetry, self.ap_ms, self.t0_ms, self._keep_position,
                    y=self._y_between)  # with the newest channels of the rows fused since the last step

    def _keep_position(self, t: float, row: np.ndarray) -> None:
        if np.isfinite(row[POS_ROWS.start]):
            self._fused_positions.append((t, row[POS_ROWS].copy()))

    def _score(self) -> None:
        """The step's bookkeeping of what it fused, done once its setpoint is out: each fused
        position's error during the mission (eq. 14 at the sample's own time) and the estimate's age."""
        if self.plan is not None:
            for t, p in self._fused_positions:
                if self._flight_phase(t) == "mission":
                    self.rec.mission_error(p - self.plan.sample(t)[1:4])
        self._fused_positions.clear()
        if self.pipe.t_est is not None:
            self.rec.estimate_age(self.ap_ms - self.t0_ms - 1000.0 * self.pipe.t_est)

    def _flight_phase(self, t: float) -> str:
        """The plan's phase, or the rotor-loss reference's once a rotor was declared lost."""
        tr = self.pipe.trajectory
        if isinstance(tr, HoldThenLand) and t >= tr.t0:
            return tr.phase(t)
        return self.plan.phase(t)

    def _t_end(self) -> float:
        """When the landing reference reaches its end (the rotor-loss landing's, if any)."""
        tr = self.pipe.trajectory
        if isinstance(tr, HoldThenLand) and tr.t_touchdown is not None:
            return tr.t_touchdown
        return self.plan.t_end

    def _landing_check(self, y) -> End | None:
        s = self.cfg.sequence
        if self._flight_phase(self.t) not in ("land", "landed"):
            return None
        z = self.meas.latest_state()
        height = math.inf if z is None else float(z[PZ]) - self._ground_z
        on_ground = z is not None and touched_down(
            height, float(z[VZ]), self._flight_phase(self.t) == "landed",
            float(np.mean(self.last_u)), self.model.weight / self.n,
            self.ap.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND, s.landed_z_m)
        # resting, or in the landing's last centimetres: the ground is about to carry what the
        # thrust does not, and the fault estimation waits in the air's estimates (FTCPipeline.set_ground_contact)
        self.pipe.set_ground_contact(on_ground or height < s.landed_z_m)
        if not on_ground:
            self._landed_since = None
            if self.t > self._t_end() + 15.0:
                self.event("landing_timeout", "not on the ground 15 s after the landing reference ended: AUTO.LAND",
                           severity=SEV.MAV_SEVERITY_WARNING)
                self._command_land(End.COMPLETED, self.last_u)
            return None
        if self._landed_since is None:
            self._landed_since = self.t
        if self.t - self._landed_since >= s.landed_hold_s:
            self.event("touchdown", "on the ground: motors idle, disarming", severity=SEV.MAV_SEVERITY_INFO)
            self._send_idle()
            cfg = self.cfg
            self._cmd = Command(self.link, (cfg.target.sysid, cfg.target.compid), self.ap, CMD_ARM, [0],
                                cfg.command_timeout_s, cfg.command_retries)
            self.phase = Phase.DISARM_WAIT
        return None

    def _log_row(self, y, out, tick_start: float, trig: str, u_sent=None, fallback: bool = False) -> None:
        tx = self.link.tx_time if self.link is not None else -math.inf
        sent = tx if tx >= tick_start else None  # the setpoint's write (a failed one: now)
        self._score()
        ref = self.pipe.trajectory.sample(self.t) if self.plan is not None else np.full(4, np.nan)
        code = PHASE_CODES["hold"] if self.phase is Phase.HOLD else PHASE_CODES.get(self._flight_phase(self.t), 0)
        self.rec.row(boot_ms=self.ap_ms, t=self.t, phase=self.phase, code=code, y=y, out=out,
                     u=self.last_u if u_sent is None else u_sent, ref=ref, tick_start=tick_start,
                     rx=self.meas.att_rx if trig == "attitude" else None, fallback=fallback, sent=sent)

    # ------------------------------------------------------------------ end
    def summary(self, end: End) -> dict:
        run = {"end": end.name, "exit_code": end.code, "text": end.text, "scenario": self.scn.name,
               "output": self.cfg.output, "clock": self.clock, "rate_hz": self.cfg.rate_hz,
               "flight_s": float(self.t) if math.isfinite(self.t) else 0.0}
        context = {"late_rows": self.pipe.n_late_rows, "fusion_lag_ms": self.meas.delay_spread_p95_ms,
                   # the autopilot clock's pace against the wall as estimated (PX4 SITL on a loaded
                   # host: below 1); 1.0 in lockstep, where the clock is not checked
                   "autopilot_clock_rate": round(self.meas.clock_rate, 4),
                   # filter steps whose time update was made between steps (FTCPipeline.prepare)
                   "prepared_steps": int(getattr(self.est, "n_prepared", 0)),
                   "estimator_steps": int(getattr(self.est, "k", 0)),
                   # steps that fused the measured vertical velocity (rotor-level plants: fuse_vz)
                   "vz_fused_steps": int(getattr(self.est, "n_vz_fused", 0)),
                   "cpu": self._cpu_use(), "wait_polls": self.n_wait_polls,
                   "pipeline_fallbacks": self.pipe.n_fallback, "nmpc_multistarts": self.pipe.multistarts,
                   # when the excitation saw the faults change (a burst; with reset_on_change, S's reset)
                   "fault_changes_s": [round(float(t), 3) for t in self.pipe.excite.change_times],
                   "first_setpoint_boot_ms": self.first_setpoint_boot_ms,
                   "t0_boot_ms": self.t0_ms, "measurement": dict(self.meas.counters),
                   "link_delay": {"one_way_ms": self.rtt.one_way_ms, "rtt_min_ms": self.rtt.rtt_min_ms,
                                  **self.rtt.counters},
                   "link": dict(self.link.counters) if self.link else {}, "config": dump(self.cfg),
                   "controller": self.ctrl.preset, "estimator": self.est_kind, "anomaly": self.cfg.anomaly,
                   "security": {**(self.link.security_stats() if self.link else {"signing": self.policy.signing}),
                                "unsigned_heartbeats_ignored": self.unsigned_heartbeats},
                   # which kernels flew, and any the AOT module lacked that numba compiled in flight
                   "kernels": {"mode": jit.mode(), "jit_fallbacks": jit.jit_fallbacks(),
                               "numba_loaded": "numba" in sys.modules}}
        plan = None if self.plan is None else {"t_mission": self.plan.t_mission, "t_land": self.plan.t_land,
                                               "t_end": self.plan.t_end}
        return self.rec.summary(run, context, dict(self.startup), plan)

    def _cpu_use(self) -> dict | None:
        """The process's CPU time over the loop (from its start, after connecting), and its share of
        the wall time: about 0.2 of a core sleeping between steps at 100 Hz (measured 0.17-0.24), 0.9-1.0
        with ``busy_wait``."""
        if self._cpu0 is None:
            return None
        wall, cpu = time.monotonic() - self._cpu0[0], time.process_time() - self._cpu0[1]
        return {"wall_s": round(wall, 3), "process_s": round(cpu, 3),
                "fraction": round(cpu / wall, 3) if wall > 0 else None}

    def _finish(self, end: End) -> None:
        try:
            self.event("end", f"{end.name}: {end.text}", severity=(SEV.MAV_SEVERITY_INFO if end is End.COMPLETED
                                                                   else SEV.MAV_SEVERITY_WARNING)
                       if self.link is not None and end not in (End.LINK_LOST, End.NO_HEARTBEAT) else None,
                       exit_code=end.code)
            s = self.summary(end)
            (self.out / "summary.json").write_text(json.dumps(s, indent=2, default=str))
            self.result = s
        finally:
            self.rec.close()
            if self.link is not None:
                self.link.close()


__all__ = ["Companion", "End"]
