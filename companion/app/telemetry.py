"""What the companion knows of the autopilot: its state, and the paper's measurement.

:class:`MeasurementAssembler` keeps the latest ATTITUDE and LOCAL_POSITION_NED with their
autopilot timestamps (``time_boot_ms``, never arrival times). :meth:`~MeasurementAssembler.take`
returns the 9-channel measurement of one control step: rows from a sample not used before are
filled, the others are NaN (the estimator predicts them), so a 50 Hz position stream under a
100 Hz loop gives a position update every other step and a stale stream gives none. Samples that
go back in time, repeat a timestamp or carry non-finite numbers are dropped and counted.

In flight the assembler also keeps the samples as time-stamped rows (:meth:`take_rows`: the 9
channels and the position sample's vertical velocity), so that
a sample that arrives late or out of order over a jittery link is fused at its own time by
:meth:`companion.core.pipeline.FTCPipeline.observe`. A row is handed out when it is complete (its
attitude, and its position when one is due at that instant) or when it is older than the fusion
lag: the 95th percentile of the one-way delay spread seen on the link, within configured bounds.
The autopilot's clock is estimated from the samples with the smallest delay (:meth:`ap_now_ms`),
as PX4's timesync does with round trips.
"""
from __future__ import annotations

import heapq
import math
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.core.frames import body_to_euler_rates, frd_euler_to_core, ned_to_core, ned_to_core_xyz, unwrap_to
from companion.app.link import Attitude, CommandAck, ExtendedSysState, Heartbeat, LocalPosition
from companion.app.settings import TelemetrySettings
from companion.base.px4 import Main, mode_name
from companion.core.model import NX, NY, PHI, PHID, PSI, PSID, PX, PY, PZ, THETA, THETAD, VX, VY, VZ, Y_ATT, Y_POS

STATE_NAMES = {e: v.name.removeprefix("MAV_STATE_") for e, v in mavlink.enums["MAV_STATE"].items()}
SENSOR_ENUM = mavlink.enums["MAV_SYS_STATUS_SENSOR"]
PREARM_BIT = mavlink.MAV_SYS_STATUS_PREARM_CHECK
# rows of the 9-channel measurement (companion.core.model: Y_ATT, Y_RATE, Y_POS) as the two samples
# fill them: ATTITUDE the angles and rates, LOCAL_POSITION_NED the position (slices: no copies)
ATT_ROWS = slice(int(Y_ATT[0]), int(Y_POS[0]))
POS_ROWS = slice(int(Y_POS[0]), NY)
# a time-stamped row carries one more column past the 9 channels: LOCAL_POSITION_NED's vertical
# velocity (core frame, up), for the excitation's vertical-drop trigger (ExcitationConfig.drop_cusum)
VZ_COL = NY
ROW_LEN = NY + 1
_NAN_ROW = np.full(ROW_LEN, np.nan)  # a new row's template (never written)


@dataclass
class AutopilotState:
    """From HEARTBEAT, EXTENDED_SYS_STATE and COMMAND_ACK of the autopilot."""

    heartbeat: Heartbeat | None = None
    hb_time: float | None = None  # monotonic arrival of the last heartbeat
    landed_state: int = 0
    acks: dict = field(default_factory=dict)  # command -> (result, monotonic time)
    sensors: tuple | None = None  # SYS_STATUS (present, enabled, health) bit masks
    texts: deque = field(default_factory=lambda: deque(maxlen=8))  # recent STATUSTEXT (severity, text)

    def on_sys_status(self, m) -> None:
        self.sensors = (int(m.onboard_control_sensors_present), int(m.onboard_control_sensors_enabled),
                        int(m.onboard_control_sensors_health))

    def on_statustext(self, m) -> None:
        self.texts.append((int(m.severity), str(m.text)))

    @property
    def ready(self) -> bool:
        """Ready to arm as the autopilot says it: HEARTBEAT system_status STANDBY (PX4 reports
        UNINIT until its preflight checks pass) or already ACTIVE."""
        hb = self.heartbeat
        return hb is not None and hb.system_status in (mavlink.MAV_STATE_STANDBY, mavlink.MAV_STATE_ACTIVE)

    def unhealthy(self) -> list[str]:
        """Names of the SYS_STATUS sensors present and enabled but not healthy, and PX4's pre-arm
        check bit when it is reported unhealthy (PX4 sets that bit in the health mask only)."""
        if self.sensors is None:
            return []
        present, enabled, health = self.sensors
        names = []
        for bit, entry in sorted(SENSOR_ENUM.items()):
            if bit & (bit - 1) or bit == 0:
                continue
            if (present & enabled & bit and not health & bit) or (
                    bit == PREARM_BIT and present & bit and not health & bit):
                names.append(entry.name.removeprefix("MAV_SYS_STATUS_"))
        return names

    def why_not_ready(self) -> str:
        hb = self.heartbeat
        state = STATE_NAMES.get(hb.system_status, str(hb.system_status)) if hb is not None else "no heartbeat"
        parts = [f"system_status {state}"]
        bad = self.unhealthy()
        parts.append(f"unhealthy: {', '.join(bad)}" if bad else
                     ("SYS_STATUS reports every sensor healthy" if self.sensors is not None else "no SYS_STATUS"))
        if self.texts:
            parts.append("autopilot said: " + " | ".join(t for _, t in list(self.texts)[-3:]))
        else:
            parts.append("no STATUSTEXT (PX4 sends its reasons only to links whose heartbeat says MAV_TYPE_GCS)")
        return "; ".join(parts)

    def on_heartbeat(self, hb: Heartbeat, now: float) -> None:
        self.heartbeat, self.hb_time = hb, now

    def on_ext(self, m: ExtendedSysState) -> None:
        self.landed_state = m.landed_state

    def on_ack(self, a: CommandAck, now: float) -> None:
        self.acks[a.command] = (a.result, now)

    @property
    def armed(self) -> bool:
        return self.heartbeat is not None and self.heartbeat.armed

    @property
    def offboard(self) -> bool:
        return self.heartbeat is not None and self.heartbeat.main_mode == Main.OFFBOARD

    @property
    def mode(self) -> str:
        hb = self.heartbeat
        return "?" if hb is None else mode_name(hb.main_mode, hb.sub_mode)


def percentile95(values) -> float:
    """``float(np.percentile(values, 95))`` (numpy's default, linear interpolation: the same
    operations, so the same number) from the few largest values, without sorting all of them
    or numpy's per-call cost: this runs inside a control step."""
    n = len(values)
    v = (n - 1) * 0.95
    lo = math.floor(v)
    if v >= n - 1:
        return float(max(values))
    top = heapq.nlargest(n - lo, values)  # descending: top[-1] is sorted index lo, top[-2] lo + 1
    a, b = top[-1], top[-2]
    g = v - lo
    d = b - a
    return float(b - d * (1 - g) if g >= 0.5 else a + d * g)


def theil_sen_slope(t, y) -> float | None:
    """The median of the slopes (y[j] - y[i]) / (t[j] - t[i]) over the pairs i < j with t[j] > t[i]
    (None without one), as numpy's ``median`` of them gives it, in plain floats."""
    n = len(t)
    s = sorted([(y[j] - y[i]) / (t[j] - t[i]) for i in range(n) for j in range(i + 1, n) if t[j] - t[i] > 0])
    if not s:
        return None
    m = len(s) // 2
    return s[m] if len(s) % 2 else (s[m - 1] + s[m]) / 2


class MeasurementAssembler:
    """ATTITUDE + LOCAL_POSITION_NED -> the core's 9-channel measurement, per-channel freshness."""

    # plausibility (found by fuzzing the link): beyond these a sample is not a measurement of a multicopter
    MAX_ANGLE = math.pi + 0.01  # rad (ATTITUDE roll, pitch, yaw are in [-pi, pi])
    MAX_RATE = 100.0  # rad/s
    MAX_POS = 1e5  # m
    MAX_VEL = 1e3  # m/s
    MAX_JUMP_MS = 3000  # a timestamp further ahead than this is held until a second sample confirms it
    CONFIRM_MS = 1000  # ... by following it within this much
    CLOCK_EARLY_MS = 5.0  # a sample may arrive at most this much before the clock allows
    CLOCK_LATE_MS = 500.0  # ... and at most this much after (older: not a live sample)
    CLOCK_CONFIRM = 10  # agreeing samples needed to move the clock anchor
    SKEW_BUCKET_MS = 500.0  # the clock rate is fitted to the least-delayed sample of each bucket
    SKEW_WINDOW = 20  # ... over this many buckets
    STEP_WINDOW_MS = 500.0  # no sample this long within STEP_MIN_MS of the offset: the clock stepped
    STEP_MIN_MS = 3.0
    STEP_GAP_MS = 2000.0

    def __init__(self, max_skew: float = TelemetrySettings.model_fields["clock_rate_tolerance"].default):
        """``max_skew``: |autopilot clock rate - 1| followed at most this (the setting
        telemetry.clock_rate_tolerance, whose comment says why)."""
        self.att: Attitude | None = None
        self.pos: LocalPosition | None = None
        self.att_rx = self.pos_rx = None  # monotonic arrival times
        self._att_gaps: deque = deque(maxlen=200)  # between new ATTITUDEs' arrivals [s]
        self._att_used = self._pos_used = -1
        self._psi = 0.0
        self.counters: Counter = Counter()
        self.new_attitude = False  # set on a new ATTITUDE, cleared by take()
        self._jump = {"attitude": None, "position": None}  # a far-ahead timestamp waiting for confirmation
        # time-stamped rows for in-flight fusion
        self.rows: dict[int, np.ndarray] = {}
        self.fused_ms = -1  # rows at or before this time are no longer wanted
        self.grid_ms: float | None = None  # fusion grid (the control period), set for the flight
        self.grid_t0_ms = 0.0
        self.pos_interval_ms = 20.0
        self._offset_ms: float | None = None  # arrival (monotonic ms) - autopilot time, minimum-delay
        self._off_t = 0.0  # wall time [ms] of _offset_ms
        self._win_start: float | None = None  # window of the fastest sample (clock steps)
        self._win_min = 0.0
        self._last_step = -math.inf
        self._skew_known = False
        self._skew = 0.0  # d(offset)/d(wall): 1 - the autopilot clock's rate
        self._buckets: deque = deque(maxlen=self.SKEW_WINDOW)  # (bucket, wall ms, least delay)
        self._spread: deque = deque(maxlen=400)  # delay above the minimum, per sample [ms]
        self._lag_ms = 0.0
        self._n_clock = 0
        self._anchors: list = []  # [offset, count, first seen] of candidate new clock anchors
        self.clock_check = True  # False: a lockstep autopilot, whose clock does not follow the wall
        self.max_skew = max_skew
        # the least-delayed samples' own one-way delay [ms] (:class:`RoundTrips`; 0: unknown). A
        # constant delay moves every arrival alike, so from the samples it reads as a clock offset:
        # measured over a link with 10 ms each way, the plan then started 10 ms in the past
        self.link_delay_ms = 0.0

    def _time_ok(self, kind: str, prev, t_ms: int) -> bool:
        """New, and not far ahead of the previous sample unless a second sample confirms the jump
        (a forged or corrupted timestamp far in the future would make every real sample 'old')."""
        if prev is None:
            return True
        if t_ms <= prev.time_boot_ms:
            self.counters[f"old_{kind}"] += 1
            return False
        if t_ms - prev.time_boot_ms <= self.MAX_JUMP_MS:
            self._jump[kind] = None
            return True
        cand = self._jump[kind]
        if cand is not None and 0 < t_ms - cand <= self.CONFIRM_MS:
            self._jump[kind] = None
            self.counters[f"time_jump_{kind}_confirmed"] += 1
            return True
        self._jump[kind] = t_ms
        self.counters[f"time_jump_{kind}"] += 1
        return False

    # -- handlers
    def on_attitude(self, a: Attitude, now: float) -> None:
        fin = math.isfinite
        r, p, y, rs, ps, ys = a.roll, a.pitch, a.yaw, a.rollspeed, a.pitchspeed, a.yawspeed
        if not (fin(r) and fin(p) and fin(y) and fin(rs) and fin(ps) and fin(ys)):
            self.counters["nonfinite_attitude"] += 1
            return
        if max(abs(r), abs(p), abs(y)) > self.MAX_ANGLE or max(abs(rs), abs(ps), abs(ys)) > self.MAX_RATE:
            self.counters["implausible_attitude"] += 1
            return
        how = self._admit("attitude", self.att, a.time_boot_ms, now)
        if how == "new":
            if self.att_rx is not None:
                self._att_gaps.append(now - self.att_rx)
            self.att, self.att_rx = a, now
            self.new_attitude = True
        if how:
            self._row_attitude(a)

    def on_position(self, p: LocalPosition, now: float) -> None:
        fin = math.isfinite
        if not (fin(p.x) and fin(p.y) and fin(p.z) and fin(p.vx) and fin(p.vy) and fin(p.vz)):
            self.counters["nonfinite_position"] += 1
            return
        if max(abs(p.x), abs(p.y), abs(p.z)) > self.MAX_POS or max(abs(p.vx), abs(p.vy), abs(p.vz)) > self.MAX_VEL:
            self.counters["implausible_position"] += 1
            return
        how = self._admit("position", self.pos, p.time_boot_ms, now)
        if how == "new":
            self.pos, self.pos_rx = p, now
        if how:
            self._row_position(p)

    def _admit(self, kind: str, prev, t_ms: int, now: float) -> str | None:
        """"new" (the newest sample), "late" (older than the newest, out of order: still a
        measurement of its own instant, for the rows) or None (dropped)."""
        if not self._clock(t_ms, now):
            return None
        if self._time_ok(kind, prev, t_ms):
            return "new"
        return "late" if prev is not None and t_ms < prev.time_boot_ms else None

    # -- time-stamped rows (in flight)
    def snap(self, t_ms: float) -> float:
        """A sample time on the fusion grid (``grid_ms`` from ``grid_t0_ms``; exact without one).
        The estimator advances in steps of dt: a row less than dt/2 after the last one would be
        dropped as late. PX4 stamps ATTITUDE and LOCAL_POSITION_NED with their own sample times
        (4-8 ms apart, attitude intervals of 4 to 12 ms): each goes into the row of its nearest
        grid instant (at most dt/2 = 5 ms from its own time)."""
        g = self.grid_ms
        if g is None:
            return t_ms
        return self.grid_t0_ms + round((t_ms - self.grid_t0_ms) / g) * g

    def _row(self, t_ms: int) -> np.ndarray | None:
        t_ms = self.snap(t_ms)
        if t_ms <= self.fused_ms:
            self.counters["late_rows"] += 1
            return None
        r = self.rows.get(t_ms)
        if r is None:
            if len(self.rows) >= 200:  # nobody is taking rows (not flying): keep the newest
                del self.rows[min(self.rows)]
            r = self.rows[t_ms] = _NAN_ROW.copy()  # (np.full costs several times a copy in a live step)
        return r

    def _attitude_channels(self, a: Attitude, keep_yaw: bool = True) -> tuple:
        """(phi, phid, theta, thetad, psi, psid) in the core frame, yaw continuous with the last."""
        phi, theta, psi = frd_euler_to_core(a.roll, a.pitch, a.yaw)
        psi = unwrap_to(psi, self._psi)
        if keep_yaw:
            self._psi = psi
        phid, thetad, psid = body_to_euler_rates(phi, theta, a.rollspeed, -a.pitchspeed, -a.yawspeed)
        return phi, phid, theta, thetad, psi, psid

    def _row_attitude(self, a: Attitude) -> None:
        r = self._row(a.time_boot_ms)
        if r is None or math.isfinite(r[ATT_ROWS.start]):
            return
        r[ATT_ROWS] = self._attitude_channels(a)

    def _row_position(self, p: LocalPosition) -> None:
        r = self._row(p.time_boot_ms)
        if r is None or math.isfinite(r[POS_ROWS.start]):
            return
        r[POS_ROWS] = ned_to_core_xyz(p.x, p.y, p.z)
        r[VZ_COL] = -p.vz

    def _offset_at(self, now_ms: float) -> float:
        """The minimum-delay offset (arrival - autopilot time) predicted at wall time ``now_ms``."""
        return self._offset_ms + self._skew * (now_ms - self._off_t)

    def _track_skew(self, now_ms: float, d: float) -> None:
        """The autopilot clock's rate against the wall, from the least-delayed sample of each
        SKEW_BUCKET_MS of wall time over the last SKEW_WINDOW buckets (the median pairwise slope of
        those minima). A simulator in lockstep with its own physics (PX4 SITL with SIH) runs a few
        % slower than the wall on a loaded host: a fixed offset would make every sample look older
        and older (measured: 1.4 %, 14 ms per s, stale after 7 s; on a loaded CI host the rate fell
        from 0.98 to 0.88 in 20 s, and a bound of 5 % let the error reach 440 ms, stale at the
        takeoff). Bounded by ``max_skew``."""
        b = int(now_ms // self.SKEW_BUCKET_MS)
        if self._buckets and self._buckets[-1][0] == b:
            if d < self._buckets[-1][2]:
                self._buckets[-1] = (b, now_ms, d)
            return
        self._buckets.append((b, now_ms, d))
        if len(self._buckets) >= 6:
            # Theil-Sen (median of the pairwise slopes): one bucket without a fast sample (the
            # first after an anchor, a burst of delay) does not tilt the fit
            slope = theil_sen_slope([x[1] for x in self._buckets], [x[2] for x in self._buckets])
            if slope is not None:
                self._skew = min(max(slope, -self.max_skew), self.max_skew)
                self._skew_known = True

    def _follow_step(self, now_ms: float, res: float) -> None:
        """An autopilot whose clock pauses (PX4 SITL in lockstep with its simulator on a busy host:
        measured 105 ms) steps the offset up for good: no later sample is as fast as before. When
        no sample of a STEP_WINDOW_MS window came within STEP_MIN_MS of the offset, the offset
        moves up to the window's fastest sample (until the clock rate is known, at most once per
        STEP_GAP_MS: a slow clock looks like steps), and not for a clock whose rate is beyond
        ``max_skew`` (such a clock is not followed: its samples end up dropped). (So a link delay that
        grows and stays is taken as the autopilot's clock after that window; samples that stop
        coming still age.)"""
        if self._win_start is None or now_ms - self._win_start >= self.STEP_WINDOW_MS:
            if (self._win_start is not None and self._win_min > self.STEP_MIN_MS
                    and (self._skew_known or now_ms - self._last_step >= self.STEP_GAP_MS)
                    and abs(self._skew) < self.max_skew):
                self._offset_ms += self._win_min
                self._last_step = now_ms
                self.counters["clock_steps_followed"] += 1
            self._win_start, self._win_min = now_ms, res
            return
        self._win_min = min(self._win_min, res)

    def _clock(self, t_ms: int, now: float) -> bool:
        """Minimum-delay estimate of the autopilot clock offset (with its rate against the wall),
        and the delay spread. Returns False for a sample whose timestamp does not fit the clock
        (arriving more than CLOCK_EARLY_MS before the least-delayed samples allow, or CLOCK_LATE_MS
        after): a corrupt or forged timestamp; such samples are dropped. A new anchor needs
        CLOCK_CONFIRM samples that agree within 50 ms of each other (a clock step of the
        autopilot, or a wrong first anchor)."""
        if not self.clock_check:
            return True
        now_ms = now * 1000.0
        d = now_ms - t_ms
        if self._offset_ms is not None:
            off = self._offset_at(now_ms)
            if off - self.CLOCK_EARLY_MS <= d <= off + self.CLOCK_LATE_MS:
                # a faster sample sets the offset; otherwise creep up 0.2 ms/s at 100 Hz (drift the
                # rate estimate has not caught yet)
                self._offset_ms = d if d < off else off + 0.002
                self._off_t = now_ms
                self._follow_step(now_ms, d - self._offset_ms)
                self._track_skew(now_ms, d)
                self._spread.append(d - self._offset_ms)
                self._n_clock += 1
                if self._n_clock % 50 == 0:
                    self._lag_ms = percentile95(self._spread)
                return True
        else:
            self._offset_ms, self._off_t = d, now_ms
            self._track_skew(now_ms, d)
            return True
        self.counters["clock_outliers"] += 1
        cands = [c for c in self._anchors if now - c[2] <= 1.0][-7:]  # clusters seen in the last second
        for c in cands:
            if abs(d - c[0]) <= 50.0:
                c[0], c[1] = min(c[0], d), c[1] + 1
                if c[1] >= self.CLOCK_CONFIRM:
                    self._offset_ms, self._off_t = c[0], now_ms
                    cands = []
                    self._spread.clear()
                    self._buckets.clear()
                    self.counters["clock_reanchored"] += 1
                break
        else:
            cands.append([d, 1, now])
        self._anchors = cands
        return False

    def attitude_gap_low_s(self) -> float | None:
        """The 5th percentile of the last 200 intervals between new ATTITUDEs' arrivals [s]: how
        soon the next one can be expected after the last (None: fewer than 20 intervals yet)."""
        n = len(self._att_gaps)
        return sorted(self._att_gaps)[n // 20] if n >= 20 else None

    def ap_now_ms(self, now: float) -> float | None:
        """The autopilot's clock now (monotonic ``now``): the least-delayed samples' stamps, plus
        the one-way delay those samples had (:attr:`link_delay_ms`, from round trips), which the
        stamps alone cannot show."""
        if self._offset_ms is None:
            return None
        return now * 1000.0 - self._offset_at(now * 1000.0) + self.link_delay_ms

    @property
    def clock_rate(self) -> float:
        """The autopilot's clock rate against the wall (1.0: same pace) as estimated."""
        return 1.0 - self._skew

    @property
    def delay_spread_p95_ms(self) -> float:
        return self._lag_ms

    def take_rows(self, now_ms: float, lag_ms: float) -> list[tuple[int, np.ndarray]]:
        """Rows to fuse now, oldest first: each complete one (attitude, and position if one is
        due at its time) and each older than ``now_ms - lag_ms``, up to the first row that is
        neither. Rows behind a handed-out one are dropped later as late."""
        out = []
        for t in sorted(self.rows):
            r = self.rows[t]
            due = False
            if self.pos is not None and self.grid_ms is not None and self.clock_check:
                # real time on the grid: PX4's position intervals vary (16-24 ms at 50 Hz), so a
                # position is due from one grid step before the nominal interval has passed
                due = t - self.snap(self.pos.time_boot_ms) >= self.pos_interval_ms - self.grid_ms - 0.5
            elif self.pos is not None:  # on the position stream's grid
                k = (t - self.snap(self.pos.time_boot_ms)) / self.pos_interval_ms
                due = abs(k - round(k)) * self.pos_interval_ms < 0.5
            complete = math.isfinite(r[ATT_ROWS.start]) and (math.isfinite(r[POS_ROWS.start]) or not due)
            if not (complete or t <= now_ms - lag_ms):
                break
            out.append((t, self.rows.pop(t)))
            self.fused_ms = t
        return out

    def oldest_row_ms(self) -> float | None:
        """The stamp of the oldest row still buffered (None: none)."""
        return min(self.rows) if self.rows else None

    def drop_rows(self) -> None:
        """Outside flight: forget the buffered rows up to the newest sample."""
        self.rows.clear()
        if self.latest_ms is not None:
            self.fused_ms = self.snap(self.latest_ms)

    # -- queries
    @property
    def latest_ms(self) -> int | None:
        """The newest autopilot timestamp seen on either stream."""
        ts = [m.time_boot_ms for m in (self.att, self.pos) if m is not None]
        return max(ts) if ts else None

    def ages_ms(self, now_ms: float) -> tuple[float, float]:
        """Age of the latest attitude and position samples at autopilot time ``now_ms``."""
        a = math.inf if self.att is None else now_ms - self.att.time_boot_ms
        p = math.inf if self.pos is None else now_ms - self.pos.time_boot_ms
        return a, p

    def pos_pending(self, interval_ms: float) -> bool:
        """True when a position sample is due at the latest attitude's timestamp (lockstep waits
        for it briefly, as the simulator sends it right after the attitude of the same step)."""
        if self.att is None or self.pos is None:
            return False
        return (self.pos.time_boot_ms < self.att.time_boot_ms
                and self.att.time_boot_ms - self.pos.time_boot_ms >= interval_ms - 0.5)

    def mark_used(self) -> tuple[bool, bool]:
        """Count this step's use of the latest samples: (attitude fresh, position fresh)."""
        att_new = self.att is not None and self.att.time_boot_ms != self._att_used
        pos_new = self.pos is not None and self.pos.time_boot_ms != self._pos_used
        if att_new:
            self._att_used = self.att.time_boot_ms
        else:
            self.counters["stale_attitude_rows"] += 1
        if pos_new:
            self._pos_used = self.pos.time_boot_ms
        else:
            self.counters["stale_position_rows"] += 1
        self.new_attitude = False
        return att_new, pos_new

    def take(self) -> tuple[np.ndarray, bool, bool]:
        """(y9, attitude fresh, position fresh) for this step; each sample is used once."""
        y = np.full(NY, np.nan)
        att, pos = self.att, self.pos
        att_new, pos_new = self.mark_used()
        if att_new:
            y[ATT_ROWS] = self._attitude_channels(att)
        if pos_new:
            y[POS_ROWS] = ned_to_core([pos.x, pos.y, pos.z])
        return y, att_new, pos_new

    def latest_position(self) -> np.ndarray | None:
        """[x, y, z] of the latest samples in the core frame (``latest_state()[POS_IDX]``
        without the attitude's trigonometry; None when either stream has not been heard)."""
        if self.att is None or self.pos is None:
            return None
        p = self.pos
        return np.array(ned_to_core_xyz(p.x, p.y, p.z))

    def latest_state(self) -> np.ndarray | None:
        """A 12-state from the latest samples (velocities from LOCAL_POSITION_NED), for a reset."""
        if self.att is None or self.pos is None:
            return None
        a, p = self.att, self.pos
        X = np.empty(NX)
        X[PHI], X[PHID], X[THETA], X[THETAD], X[PSI], X[PSID] = self._attitude_channels(a, keep_yaw=False)
        X[PX], X[PY], X[PZ] = ned_to_core([p.x, p.y, p.z])
        X[VX], X[VY], X[VZ] = ned_to_core([p.vx, p.vy, p.vz])
        return X if np.all(np.isfinite(X)) else None


class RoundTrips:
    """The link's one-way delay from MAVLink TIMESYNC round trips, as PX4's timesync measures its
    own: a request carries our clock in ``ts1`` (monotonic ns) and ``tc1`` 0, the autopilot answers
    with its clock in ``tc1`` and our ``ts1`` back. Half the least round trip of the last
    ``window`` answers is the one-way delay of the least-delayed messages (a symmetric link;
    processing and queueing only add to a round trip, so the least one is the link's).

    Only answers to requests of ours count: ``ts1`` must be one we sent and not yet answered (an
    autopilot's own requests, ``tc1`` 0, and forged or repeated answers are counted and dropped)."""

    MAX_RTT_MS = 1000.0  # an answer later than this is not a measure of the link

    def __init__(self, window: int = 50):
        self._sent: deque = deque(maxlen=32)  # ts1 of the requests not yet answered
        self._rtt: deque = deque(maxlen=window)
        self.counters: Counter = Counter()

    def request(self, now: float) -> int:
        """The ``ts1`` of a request sent at monotonic ``now`` [s]."""
        ts1 = int(now * 1e9)
        self._sent.append(ts1)
        self.counters["requests"] += 1
        return ts1

    def on_timesync(self, tc1: int, ts1: int, now: float) -> bool:
        """A TIMESYNC received at monotonic ``now`` [s]; True when it was an answer to us."""
        if tc1 == 0:
            self.counters["their_requests"] += 1
            return False
        if ts1 not in self._sent:
            self.counters["foreign_answers"] += 1
            return False
        self._sent.remove(ts1)
        rtt = (now * 1e9 - ts1) / 1e6
        if not 0.0 <= rtt <= self.MAX_RTT_MS:
            self.counters["foreign_answers"] += 1
            return False
        self._rtt.append(rtt)
        self.counters["answers"] += 1
        return True

    @property
    def rtt_min_ms(self) -> float | None:
        return min(self._rtt) if self._rtt else None

    @property
    def one_way_ms(self) -> float:
        """Half the least recent round trip [ms] (0 before any answer)."""
        return 0.5 * min(self._rtt) if self._rtt else 0.0


__all__ = ["AutopilotState", "MeasurementAssembler", "RoundTrips", "ATT_ROWS", "POS_ROWS", "percentile95", "theil_sen_slope"]
