"""Algorithm 1 of the paper as one object: measurement in, thrusts out.

    1. screen the measurement Y_k for anomalies (detector: inflates R of flagged channels)
    2. state and fault estimate X_k, theta_k (EKF / AEKF; or the truth, when a run asks for it)
    3. solve the NMPC from X_k with theta_k held along the horizon
    4. apply the first move

The pipeline is pure: no clock, no I/O. The in-process experiments and the MAVLink companion
both drive this same object. :meth:`FTCPipeline.step` is one period with a measurement of that
instant (in-process, lockstep). Over a real link measurements arrive late, irregularly and out of
order; there :meth:`FTCPipeline.observe` fuses each time-stamped row at its own time (predicting
through the gap with the commands that were applied in it) and :meth:`FTCPipeline.command`
plans from the estimate predicted forward to the time of the command. It never returns a non-finite or out-of-range command: a failed or
invalid step yields the NMPC fallback (hover trim corrected by the fault estimate) and says so.
"""
from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from companion.core.isolation import RATE_ROWS, Isolation, OnsetIsolator
from companion.core.model import MEAS_IDX, NX, NY, PSI, PZ, TRACK_IDX, VZ, Model
from companion.core.nmpc import NMPC, NMPCResult, SolveStatus
from companion.core.trajectories import HoldThenLand, Trajectory


MAX_GAP_STEPS = 200  # observe() predicts through at most this many steps (the command log holds 256)


class Estimator(Protocol):
    """What the pipeline needs of a state/fault estimator."""

    def reset(self, x0: np.ndarray) -> None: ...

    def step(self, y: np.ndarray, u_applied: np.ndarray, r_diag: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]: ...


class Screen(Protocol):
    """What the pipeline needs of its measurement screen (the anomaly detector
    :class:`companion.core.anomaly.Detector`, or :class:`PassThrough`): per-channel flags and the
    R diagonal to use."""

    def screen(self, y: np.ndarray, r_diag: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class Excitation:
    """Zero-mean multi-sine added to the NMPC's thrusts (see :class:`ExcitationConfig`)."""

    #: the burst's ramp down when the config leaves it open (``burst_ramp_s: null``) and the vehicle
    #: is not the controller's model. Measured on the realistic hover (12 s, seeds 0-5, mean position
    #: error after 2 s): a step 0.073-0.101 m (median 0.086), 1 s 0.057-0.072 (0.065), 2 s 0.058-0.072 (0.065)
    RAMP_OFFSET_FREE_S = 1.0

    def __init__(self, cfg, n_motors: int, dt: float, offset_free: bool = False):
        self.cfg = cfg
        ramp = cfg.burst_ramp_s
        self.ramp_s = float(ramp if ramp is not None else (self.RAMP_OFFSET_FREE_S if offset_free else 0.0))
        f = np.resize(np.asarray(cfg.frequencies_hz, float), n_motors)
        self.w = 2 * np.pi * f
        self.phase = 1.1 * np.arange(n_motors)
        self.window = max(1, int(round(cfg.trigger_window_s / dt)))
        # the drop sum that is evidence for the pair test (drop_seen; the pipeline sets it from the
        # pair test's pair_drop_cusum, inf: none asked for)
        self.evidence_level = math.inf
        # called when a change starts a burst, with its trigger: "estimate" (the fault estimate
        # moved) or "drop" (the vertical-drop sum)
        self.on_change: Callable[[str], None] | None = None
        self.reset()

    def reset(self) -> None:
        """A new start: no burst, and the start-up (``startup_s``) counted from the next call."""
        self.hist: list[np.ndarray] = []
        self.burst_until = -np.inf
        self.t0: float | None = None
        self.drop_sum = 0.0
        self.drop_times: list[float] = []  # when the vertical-drop trigger started a burst
        # when a trigger started a burst outside the start-up with none running: a change of the
        # faults, which on_change is told of (the pipeline's covariance resetting:
        # EstimatorConfig.reset_on_change)
        self.change_times: list[float] = []
        self.vz_t = -math.inf  # when a measured vertical velocity was last watched
        self.drop_high_t = -math.inf  # when the sum was last at or above evidence_level (or fired)

    def _start_burst(self, t: float, trigger: str) -> None:
        if self.t0 is None:
            self.t0 = t
        if t >= self.burst_until and t - self.t0 >= self.cfg.startup_s:
            self.change_times.append(t)
            if self.on_change is not None:
                self.on_change(trigger)
        # in the estimator's start-up the burst is its identification and ends with it
        end = t + self.cfg.burst_s
        self.burst_until = min(end, self.t0 + self.cfg.startup_s) if t - self.t0 < self.cfg.startup_s else end

    def observe_vz(self, t: float, vz_measured: float, vz_estimate: float) -> bool:
        """The vertical-drop trigger (``drop_cusum``): a stopped rotor takes a sixth of the thrust at
        once, a stopped pair a third, and the measured vertical velocity shows it within a few
        steps, while the fault estimate may not move (the offset-free estimator's disturbance takes
        a pair's lost thrust first, slowly) and the pair test waits for the burst's excitation.
        ``vz_estimate`` is the estimator's prediction for the measurement's time (its prior): the
        estimator that fuses the measured vertical velocity follows it in its estimate, and the
        drop shows only in what it predicted (against the estimate after the fusion, the sum
        never reached the threshold on the realistic plant's stopped pairs). Returns True when it
        started a burst."""
        c = self.cfg
        if c.mode != "on_change" or c.drop_cusum is None or not math.isfinite(vz_measured):
            return False
        self.vz_t = t
        self.drop_sum = max(0.0, self.drop_sum + (vz_estimate - vz_measured) / c.drop_std_mps - c.drop_slack)
        if self.drop_sum >= self.evidence_level:
            self.drop_high_t = t
        if self.drop_sum <= c.drop_cusum:
            return False
        self.drop_high_t = t
        self.drop_sum = 0.0
        self.drop_times.append(t)
        self._start_burst(t, "drop")
        return True

    def drop_seen(self, t: float, memory_s: float) -> bool:
        """Whether the vertical-drop sum reached :attr:`evidence_level` (or the trigger fired)
        within ``memory_s`` before t; True when no evidence is asked for (an infinite level), or when
        no measured vertical velocity was watched in that time (no evidence either way: the sum does
        not run without one, or without ``drop_cusum``)."""
        return (self.evidence_level == math.inf or t - self.vz_t > memory_s
                or t - self.drop_high_t <= memory_s)

    def __call__(self, t: float, theta_hat: np.ndarray) -> np.ndarray:
        c = self.cfg
        if c.mode == "off":
            return np.zeros_like(self.w)
        amp = c.amplitude_n
        if c.mode == "on_change":
            self.hist.append(np.array(theta_hat, float))
            if len(self.hist) > self.window:
                self.hist.pop(0)
            if self.t0 is None:
                self.t0 = t
            if np.abs(self.hist[-1] - self.hist[0]).max() > c.trigger_theta:  # (np.max's wrapper costs more)
                self._start_burst(t, "estimate")
            if t < self.burst_until:
                amp = max(amp, c.burst_amplitude_n)
            elif t < self.burst_until + self.ramp_s:
                # an abrupt end, at whatever phase the sines are in, is a torque kick (up to 0.6 N per
                # motor from 0.8 to 0.2 N): it rolled the realistic vehicle 12 deg and 0.18 m off
                left = 1.0 - (t - self.burst_until) / self.ramp_s
                amp = max(amp, amp + (c.burst_amplitude_n - amp) * left)
        return amp * np.sin(self.w * t + self.phase)

    def identifying(self, t: float) -> bool:
        """Whether t is in the start-up's identification (the first ``startup_s`` from the first
        excited step since the reset; on-change excitation only)."""
        c = self.cfg
        return c.mode == "on_change" and self.t0 is not None and t - self.t0 < c.startup_s

    @property
    def n_drop_triggers(self) -> int:
        return len(self.drop_times)

    @property
    def n_changes(self) -> int:
        return len(self.change_times)

    @property
    def bursting(self) -> bool:
        return np.isfinite(self.burst_until)


class PassThrough:
    """No anomaly screening: every channel passes with its nominal variance (NaN still flagged)."""

    def screen(self, y, r_diag):
        flags = ~np.isfinite(y)
        return flags, r_diag


@dataclass(frozen=True)
class RotorLossPolicy:
    """What the pipeline does once a rotor is declared lost (a stopped rotor isolated at onset, see
    :mod:`companion.core.isolation`): the NMPC flies on the rotors left with yaw given up
    (:meth:`companion.core.nmpc.NMPC.set_lost`) and, with ``hold``, the reference becomes a hold
    of the position estimated at the detection (a mission is not flown on five rotors), the
    landing commanded ``land_after_s`` later (None: when :meth:`FTCPipeline.land` is called)
    at ``land_speed_mps`` down to ``z_ground``."""

    hold: bool = True
    # how long the estimates of the other motors are held after a declaration. None: for good when
    # the estimator takes the vehicle for not its own model (it estimates a disturbance: the rotor-level
    # plants), where the adaptive law otherwise put the model error into the rotors left, the idle
    # opposite rotor's estimate ran to 1 within 0.8 s and the vehicle flipped (docs/rotor_loss.md);
    # 0 on the paper's plant, whose exact model lets the law refine them (held: 15 of 18)
    hold_faults_s: float | None = None
    onset_s: float = 0.3  # the disturbance estimate is restored to its value this long before a declaration
    # ... and this long before an opposite pair's: a pair moves no torque at equal thrusts, so it is
    # named only once the excitation shows it (up to 0.75 s after the loss, realistic plant), while
    # the disturbance estimate has been taking its thrust from the start. Restored from 0.3 s
    # before, it kept -2.0 of the -3.4 m/s^2 it had reached (-0.9 before the loss) and the hold
    # rolled +-0.5 rad (realistic hover, rotors 5+6, seed 2002: yaw 0.34 rad); from 1 s before,
    # -0.9 and 0.27 rad (docs/rotor_loss.md)
    pair_onset_s: float = 1.0
    land_after_s: float | None = 5.0
    land_speed_mps: float = 0.5
    z_ground: float = 0.0


@dataclass
class StepOutput:
    u: np.ndarray
    x_hat: np.ndarray
    theta_hat: np.ndarray
    flags: np.ndarray
    result: NMPCResult
    alerts: tuple[str, ...] = ()  # what the controller reports (see FTCPipeline.ALERTS)


@dataclass
class FTCPipeline:
    model: Model
    nmpc: NMPC
    trajectory: Trajectory
    estimator: Estimator | None = None  # None: the caller passes the true state (``truth`` runs)
    detector: Screen = field(default_factory=PassThrough)
    r_nominal: np.ndarray | None = None
    rotor_loss: RotorLossPolicy = field(default_factory=RotorLossPolicy)

    #: how far back the disturbance estimate is kept [s] (the longest onset a declaration restores)
    DIST_LOG_S = 2.0

    def __post_init__(self):
        n = self.model.n_motors
        self.u_prev = self.model.hover_thrust()
        self.theta_hat = np.zeros(n)
        self.x_hat = np.zeros(NX)
        if self.r_nominal is None:
            self.r_nominal = np.full(NY, 1e-4)
        self.n_fallback = 0
        self.n_anomalies = 0
        # an estimator with a disturbance takes the vehicle for not its own model (the rotor-level plants)
        self.excite = Excitation(self.nmpc.cfg.excitation, n, self.model.dt,
                                 offset_free=getattr(self.estimator, "n_dist", 0) > 0)
        self.u_applied = self.u_prev.copy()
        self.flags = np.zeros(NY, dtype=bool)
        self.t_est: float | None = None  # time of the estimate (observe/command); None: step() only
        self._u_log: deque = deque(maxlen=256)  # (t, u) of the commands, for observe's prediction
        self.n_late_rows = 0  # rows not newer than the estimate (dropped by observe)
        self._nan_row = np.full(NY, np.nan)
        iso = getattr(getattr(self.estimator, "cfg", None), "isolation", None)
        self.isolator = OnsetIsolator(self.model, iso, np.sqrt(self.r_nominal[list(RATE_ROWS)])) if (iso is not None and iso.enabled
                                                           and getattr(self.estimator, "adaptive", False)) else None
        self.isolations: list[tuple[float, Isolation]] = []  # (time, what was isolated)
        self.lost = np.zeros(n, dtype=bool)  # rotors declared lost
        self.any_lost = False  # self.lost.any(), kept with it (asked several times a step)
        self.rotor_losses: list[tuple[float, int]] = []  # (time, motor index) of each declaration
        iso_cfg = getattr(self.isolator, "cfg", None)
        level = getattr(iso_cfg, "pair_drop_cusum", None) if getattr(self.isolator, "pairs", ()) else None
        self.excite.evidence_level = math.inf if level is None else float(level)
        self._pair_drop_memory_s = float(getattr(iso_cfg, "pair_drop_memory_s", 1.0))
        if getattr(getattr(self.estimator, "cfg", None), "reset_on_change", False):
            self.excite.on_change = self._fault_change  # (a bound method: a copy of the pipeline calls its own)
        self.stopped_theta = float(getattr(iso_cfg, "stopped_theta", 0.75))
        self._confirm_steps = max(1, int(round(getattr(iso_cfg, "stopped_confirm_s", 0.05) / self.model.dt)))
        self._stopped_count = np.zeros(n, dtype=np.int64)
        # Once a rotor is lost on a vehicle whose motors lag (the estimator assumes a motor time
        # constant: the rotor-level plants), the NMPC flown is another one: horizon_nc_rotor_lost
        # moves, predicting the lag. Measured on the realistic plant, hover, 6 rotors x 3 seeds:
        # one held move without the lag 15 of 18 survived, with it 16, three moves with it 18 but
        # a growing vertical oscillation in the hold (touchdowns up to 3 m/s), two moves 18 landed
        # at 0.22 m/s at most, the hold within 0.09 m (docs/rotor_loss.md). The healthy flight
        # keeps the configured NMPC without the lag (with it one realistic lemniscate of four
        # tipped over at the start: docs/rotor_loss.md). The same moves without a lag on a
        # rotor-level plant whose motors do not lag (`matched`: the offset-free estimator, no
        # motor time constant): with the configured single move the lemniscate's rotor 6 flipped
        # in 3 seeds of 3 (tilt 83-86 deg, spinning at 2.6-3.8 rad/s), with two it landed.
        tau = float(getattr(getattr(self.estimator, "cfg", None), "motor_time_constant_s", 0.0) or 0.0)
        self._nmpc_nominal = self.nmpc  # the configured NMPC: the start, and an opposite pair lost
        self._nmpc_rotor_lost = None
        if (tau > 0.0 or getattr(self.estimator, "n_dist", 0) > 0) and hasattr(self.nmpc, "set_motor_lag"):
            # built now, not at the loss: its first solve compiles or loads kernels
            self._nmpc_rotor_lost = self._nmpc_variant(self.nmpc.cfg.horizon_nc_rotor_lost, tau)
        # The healthy flight on a vehicle whose motors lag, after the start: the NMPC of
        # horizon_nc_lagging moves predicting the lag, with its own input-rate weight (the default
        # preset: 2 moves, r_rate_lagging 0.3; the live companion with --output rates keeps the
        # single move, the autopilot's rate loop steering the attitude). One held move steers the
        # attitude only through the position terms of a 1 s plan; measured in-process on the
        # realistic hover, one weak motor (0.1-0.9 on each of motors 1-6, 4 seeds) flipped 44 of 216
        # flights with it (the roll grew to 25 deg in 0.5 s after a 0.2 loss on motor 1), 12 with
        # the two moves; one move with the lag flipped as many as one without it (21 of 72), and
        # two moves without the lag held the hover in a growing altitude oscillation
        # (docs/estimation.md, "One weak motor on the realistic plant").
        c = self.nmpc.cfg
        self._nmpc_lagging = (self._nmpc_variant(c.horizon_nc_lagging, tau, c.r_rate_lagging)
                              if tau > 0.0 and hasattr(self.nmpc, "set_motor_lag")
                              and c.horizon_nc_lagging != c.horizon_nc else None)
        self._t_start: float | None = None  # the time of the first plan since the reset
        self._start_tilt: float | None = None  # the configured NMPC's tilt bound now (None: its own)
        # the disturbance estimate of the last steps, to give back what a stopped rotor's onset put
        # there once the rotor is named
        self._dist_log: deque = deque(maxlen=int(round(self.DIST_LOG_S / self.model.dt)) + 1)
        self.on_ground = False  # resting on the ground (set_ground_contact): fault estimation held
        self._margin_theta: np.ndarray | None = None  # theta of the last hover-margin check
        self._hover_gap = 0.0
        self._warm_up()

    def _fault_change(self, trigger: str) -> None:
        """A change of the faults seen by the excitation's ``trigger``: covariance resetting
        (EstimatorConfig.reset_on_change). Where the fault estimate moved, S restarts whole, the
        disturbance's block too; where the vehicle dropped, its motor block only: a stopped rotor
        or pair takes thrust at once, and a disturbance restarted with it took that thrust instead
        (realistic lemniscate, pair 3+4: held within 1.50 m, against 0.39 m with the motor block
        only; docs/estimation.md, "Covariance resetting")."""
        self.estimator.restart_fault_gain(disturbance=trigger == "estimate")

    def _nmpc_variant(self, horizon_nc: int, tau: float, r_rate: float | None = None):
        """The configured NMPC with ``horizon_nc`` moves, predicting a motor lag ``tau`` [s] if > 0,
        with the input-rate weight ``r_rate`` if given."""
        update = {"horizon_nc": horizon_nc} | ({} if r_rate is None else {"r_rate": r_rate})
        nmpc = type(self.nmpc)(self.model, self.nmpc.cfg.model_copy(update=update))
        if tau > 0.0:
            nmpc.set_motor_lag(tau)
        return nmpc

    def _warm_up(self) -> None:
        """Run the detector and estimator kernels once on copies (JIT compile or cache load), so
        the first control period of a live flight does not stall; the originals are untouched."""
        x = np.zeros(NX)
        x[PZ] = 1.0
        y = x[MEAS_IDX]
        copy.deepcopy(self.detector).screen(y, self.r_nominal)
        self.model.step(x, self.u_prev)  # predicted_state(): the live loop's first command uses it
        # (measured: with model.py's numba cache cold, the first live step stalled 1.05 s
        # compiling it and the companion declared the link lost)
        if self.estimator is not None:
            est = copy.deepcopy(self.estimator)
            est.reset(x)
            est.step(y, self.u_prev, self.r_nominal)

    def reset(self, x0: np.ndarray, u0: np.ndarray | None = None, t: float | None = None) -> None:
        """Start from state x0 (at time t, for :meth:`observe`), with the command u0 applied."""
        self.x_hat = np.asarray(x0, float).copy()
        self.u_prev = self.model.hover_thrust() if u0 is None else np.asarray(u0, float).copy()
        self.u_applied = self.u_prev.copy()
        self.theta_hat = np.zeros(self.model.n_motors)
        for other in (self._nmpc_rotor_lost, self._nmpc_lagging):
            if other is not None:
                other.set_lost(np.zeros(self.model.n_motors, dtype=bool))
        self.nmpc = self._nmpc_nominal
        self._t_start = None
        self.nmpc.reset(self.u_prev)
        self.excite.reset()
        self.t_est = t
        self._u_log.clear()
        if t is not None:
            self._u_log.append((t, self.u_applied.copy()))
        if self.estimator is not None:
            self.estimator.reset(self.x_hat)
        if self.isolator is not None:
            self.isolator.reset(warmup=True)
            self.isolations.clear()
        self.lost[:] = False
        self.any_lost = False
        self.on_ground = False  # (the estimator's reset lets its adaptation run)
        self._stopped_count[:] = 0
        self._dist_log.clear()
        self.rotor_losses.clear()
        if isinstance(self.trajectory, HoldThenLand):  # back to the reference the loss replaced
            self.trajectory = self.trajectory.before
        if hasattr(self.nmpc, "set_lost"):
            self.nmpc.set_lost(self.lost)

    # ------------------------------------------------------------------ asynchronous measurements
    def _u_at(self, t: float) -> np.ndarray:
        """The command acting over the step [t, t + dt): the latest one issued before t + dt.

        A command issued inside a step acts over that step: the autopilot integrates each step
        with the command it holds at the step's end (and in lockstep commands fall on the grid).
        """
        end = t + self.model.dt * (1.0 - 1e-6)
        for tc, u in reversed(self._u_log):
            if tc < end:
                return u
        return self._u_log[0][1] if self._u_log else self.u_applied

    def observe(self, t: float, y: np.ndarray, vz: float | None = None) -> bool:
        """Fuse the measurement row ``y`` (9 channels, NaN = not measured) taken at time t;
        ``vz``: the vertical velocity measured at t (core frame, up; None or NaN: none), for the
        excitation's vertical-drop trigger and, where its config fuses it (``fuse_vz``: the
        rotor-level plants), the estimator's tenth row.

        The estimate is predicted from its own time to t in steps of dt with the commands that
        were in force (rows with NaN, the last one carrying y), so a row that arrives late or
        after a gap is fused where it belongs. A row not newer than the estimate (by at least
        dt/2) is dropped, counted in ``n_late_rows``; returns whether it was fused.
        """
        if self.estimator is None:
            raise ValueError("observe needs an estimator")
        dt = self.model.dt
        if self.t_est is None:
            self.t_est = t - dt
        k = int(round((t - self.t_est) / dt))
        if k < 1:
            self.n_late_rows += 1
            return False
        if k > MAX_GAP_STEPS:  # a long gap (the failsafes have long acted): bound this step's work
            self.t_est += (k - MAX_GAP_STEPS) * dt
            k = MAX_GAP_STEPS
        y = np.asarray(y, float)
        flags, r_diag = self.detector.screen(y, self.r_nominal)
        self.n_anomalies += int(flags.any())
        for j in range(k):
            x_prev = self.x_hat if j == 0 else x
            u_j = self._u_at(self.t_est + j * dt)
            last = j == k - 1
            x, th = self.estimator.step(y if last else self._nan_row, u_j, r_diag, vz=vz if last else None)
        self.t_est += k * dt
        self.x_hat, self.theta_hat = x, self._theta_flown(th)
        self._watch(self.t_est, y if k == 1 else self._nan_row, x_prev, u_j, vz)
        self.flags = flags
        return True

    def set_ground_contact(self, on: bool) -> None:
        """Whether the vehicle rests on the ground (the caller's landing check says so: the last
        centimetres of a landing and the wait before the motors stop). While it does, the ground
        carries what the thrust does not, a force no model here has: the estimator's adaptive law is
        held (the faults and the disturbance stay as they were in the air), and nothing looks for a
        change of the faults: no excitation, no onset isolation, no stopped rotor named. Measured on
        the live landings before this existed (realistic plant): the estimates rose from 0.06 to
        0.2-1.0 within 0.3 s of touching down, a pair was named lost (then 5 s of holding on the
        ground instead of stopping), and the NMPC commanded 8 N on one motor and 0 on others."""
        on = bool(on)
        if on == self.on_ground:
            return
        self.on_ground = on
        hold = getattr(self.estimator, "hold_adaptation", None)
        if hold is not None:
            hold(on)
        if not on:
            self._stopped_count[:] = 0

    def _watch(self, t: float, y: np.ndarray, x_prev: np.ndarray, u: np.ndarray, vz: float | None) -> None:
        """After the estimator's step: the excitation's vertical-drop trigger and the onset
        isolator, in the air only (:meth:`set_ground_contact`)."""
        if self.on_ground:
            self._log_disturbance(t)
            return
        if vz is not None:
            self.excite.observe_vz(t, float(vz), float(self.estimator.x_prior[VZ]))
        self._isolate(t, y, x_prev, u)

    def _theta_flown(self, th: np.ndarray) -> np.ndarray:
        """The estimator's fault estimate in [0, 1], 1 for the rotors declared lost."""
        th = th.clip(0.0, 1.0)
        return np.where(self.lost, 1.0, th) if self.any_lost else th

    def _confirm_stopped(self, t: float) -> None:
        """A motor whose estimated loss has stayed at or above ``stopped_theta`` for
        ``stopped_confirm_s`` is declared lost (the adaptive law finishing what an onset isolation
        at a lower level started, or alone where the isolator is off)."""
        if not getattr(self.estimator, "adaptive", False) or self.any_lost:
            # after a declaration the estimates of the rotors left are not evidence of a loss: the
            # rotor opposite a lost one idles (its estimate is unobservable) and the vehicle flies
            # far from the trim the estimates were tuned at (measured on the realistic plant: a
            # healthy rotor declared lost 0.1-1.1 s after the true one, then a flip)
            return
        if self.theta_hat.max() < self.stopped_theta:
            # the common case, without the arrays below: no estimate near a stop, so no count runs
            # (a NaN estimate makes the max NaN and takes the full path, where it reads as 0)
            if self._stopped_count.any():
                self._stopped_count = np.zeros_like(self._stopped_count)
            return
        th = np.nan_to_num(self.theta_hat, nan=0.0)
        hi = th >= self.stopped_theta
        # a rotor stops alone (or with its opposite partner): with the other estimates high too the
        # filter has lost the vehicle, not a rotor (measured on a plant with unmodelled delay and
        # drag: every estimate above 0.75 before any fault); and with the others at a quarter of the
        # level, a uniform loss overshooting on two rotors, not a stop (measured on the paper's
        # plant, Fig. 3: a uniform 0.27 loss read as 0.85 / 0.81 on rotors 5 and 6 with the others
        # at 0.24-0.33, and the pair was declared lost)
        if hi.any() and (hi.sum() > 2 or np.any(th[~hi] >= 0.25 * self.stopped_theta)):
            hi[:] = False
        self._stopped_count = np.where(hi, self._stopped_count + 1, 0)
        ready = np.flatnonzero(self._stopped_count >= self._confirm_steps)
        if ready.size:
            self.declare_lost(t, ready)

    def _log_disturbance(self, t: float) -> None:
        d = getattr(self.estimator, "disturbance", None)
        if d is not None:
            self._dist_log.append((t, np.array(d, float)))

    def _isolate(self, t: float, y: np.ndarray, x_prev: np.ndarray, u: np.ndarray) -> None:
        """The onset isolator on this step's raw rates (missing rows break its window; spikes are its
        own check, since the detector also flags the onset of a real fault); a
        single-motor isolation restarts the estimator's adaptive law from it."""
        self._log_disturbance(t)
        if self.isolator is None:
            self._confirm_stopped(t)
            return
        # the model of this measurement is driven with the thrusts that acted over its step (through
        # the motor lag and the measurement delay the estimator assumes), not the commands
        u_acted = getattr(self.estimator, "u_measured", None)
        # a stopped pair loses a third of the thrust, and the measured vertical velocity shows it
        # (IsolationConfig.pair_drop_cusum)
        iso = self.isolator.step(y, x_prev, u if u_acted is None else u_acted, self.theta_hat, u_command=u,
                                 pairs=self.excite.drop_seen(t, self._pair_drop_memory_s))
        if iso is not None and self.any_lost:
            # once a rotor is lost, a second isolation is the recovery's own transient (measured on
            # the realistic plant: rotor 4 named 0.8 s after rotor 2 stopped, rotor 4 (the idle
            # opposite one) 1.3 s after rotor 3); an opposite pair moves no torque and is found by
            # the adaptive law (_confirm_stopped), not here
            iso = None
        if iso is None:
            self._confirm_stopped(t)
            return
        motors = [iso.motor] if iso.partner is None else [iso.motor, iso.partner]
        th = iso.theta0.copy()
        th[motors] = iso.theta_after
        th[self.lost] = 1.0
        self.estimator.seed_fault(th)
        self.theta_hat = np.clip(th, 0.0, 1.0)
        self.isolations.append((t, iso))
        if iso.theta_after >= self.stopped_theta:
            self.declare_lost(t, motors)

    def declare_lost(self, t: float, motors) -> None:
        """Rotors ``motors`` (0-based) are lost from time t: their fault is 1 for the estimator
        and the NMPC, their commands pinned at the lower bound, yaw given up, and the reference
        switched by :attr:`rotor_loss` (the first loss only)."""
        new = [int(m) for m in motors if not self.lost[int(m)]]
        if not new:
            return
        trial = self.lost.copy()
        trial[new] = True
        if self.model.hover_allocation(trial.astype(float))[1] > 1e-3 * self.model.weight:
            # the rotors left could not hover: not a loss to fly through (the no_hover_margin
            # alert and the failsafes speak for it); the estimate is not trusted that far
            return
        self.lost[new] = True
        self.any_lost = True
        self.rotor_losses.extend((t, m) for m in new)
        th = np.where(self.lost, 1.0, np.nan_to_num(self.theta_hat, nan=0.0))
        if self.estimator is not None:
            hold = self.rotor_loss.hold_faults_s
            if hold is None:
                hold = math.inf if getattr(self.estimator, "disturbance", None) is not None else 0.0
            self.estimator.seed_fault(th, hold_s=hold)
            onset = t - min(self.DIST_LOG_S, self.rotor_loss.pair_onset_s if len(new) > 1 else self.rotor_loss.onset_s)
            before = [d for td, d in self._dist_log if td <= onset]
            if before and hasattr(self.estimator, "seed_disturbance"):
                self.estimator.seed_disturbance(before[-1])
        self.theta_hat = th
        # a single rotor lost: the NMPC of several moves with the motor lag. Not for an opposite
        # pair: on the four rotors left (rank 3, yaw locked to roll) its three moves drove a growing
        # altitude oscillation (measured, realistic hover, rotors 3+4 stopped: 1.45-2.49 m and a
        # 2.25 m/s touchdown; with the configured single move 2.00-2.13 m); two moves landed 7 of 9
        # realistic pairs below 1 m/s (1.27 and 1.59 m/s), the single move 9 of 9
        if (self._nmpc_rotor_lost is not None and self.nmpc is not self._nmpc_rotor_lost
                and int(self.lost.sum()) == 1):
            self._nmpc_rotor_lost.reset(self.u_prev)
            self.nmpc = self._nmpc_rotor_lost
        elif self.nmpc is self._nmpc_lagging:  # an opposite pair: the configured NMPC (see above)
            self._nmpc_nominal.reset(self.u_prev)
            self.nmpc = self._nmpc_nominal
        if hasattr(self.nmpc, "set_lost"):
            self.nmpc.set_lost(self.lost)
        pol = self.rotor_loss
        if pol.hold:
            self.hold(t)
            if pol.land_after_s is not None:
                self.trajectory.land(t + pol.land_after_s)

    def hold(self, t: float) -> None:
        """From time t, hold the position estimated now (then land on :meth:`land`), as after a
        rotor loss; a hold already in place is kept."""
        if not isinstance(self.trajectory, HoldThenLand):
            x, pol = self.x_hat, self.rotor_loss
            self.trajectory = HoldThenLand(self.trajectory, t, x[TRACK_IDX], pol.land_speed_mps,
                                           pol.z_ground)

    def land(self, t: float) -> bool:
        """Command the landing of a rotor-loss hold at time t; False when there is no such hold."""
        if isinstance(self.trajectory, HoldThenLand):
            self.trajectory.land(t)
            return True
        return False

    @property
    def multistarts(self) -> dict[str, int]:
        """Solves made a second time from the recovery start, over this pipeline's NMPCs
        (:meth:`~companion.core.nmpc.NMPC._solve_recovery`), and how many of them flew its plan."""
        ms = [n for n in (self._nmpc_nominal, self._nmpc_rotor_lost, self._nmpc_lagging) if n is not None]
        return {"solved_twice": sum(int(getattr(n, "n_multistarts", 0)) for n in ms),
                "recovery_flown": sum(int(getattr(n, "n_recovery_won", 0)) for n in ms)}

    def predicted_state(self, t: float) -> np.ndarray:
        """The estimate predicted from its time to t with the model, the fault estimate and the
        commands in force (the estimate itself when t is not later)."""
        x = self.x_hat
        if self.t_est is None:
            return x
        dt = self.model.dt
        k = int(round((t - self.t_est) / dt))
        for j in range(max(0, k)):
            x = self.model.step(x, self._u_at(self.t_est + j * dt), self.theta_hat)
        return x

    def prepare(self) -> None:
        """The preparation phase of the next step (as in a real-time iteration scheme): the work of
        the next :meth:`observe` that needs nothing of its measurement, done once this step's
        setpoint is out (the live loop: just before the next measurement can come). The detector's
        advance on the last sample (the ESN's learning, reservoir update and next prediction) and
        the estimator's time update to the next row's time with the command acting over it. Neither changes a result: each is made again, the same, if the next
        row is not the one prepared for (a gap, a reset, a seeded fault, another command)."""
        advance = getattr(self.detector, "advance", None)
        if advance is not None:
            advance()
        est = self.estimator
        if est is not None and self.t_est is not None and hasattr(est, "prepare"):
            est.prepare(self._u_at(self.t_est))

    def set_applied(self, u: np.ndarray) -> None:
        """What the actuators were actually given for the last command (e.g. after the
        autopilot's own allocation), for the estimator and the input-rate reference."""
        u = np.asarray(u, float)
        self.u_applied = self.u_prev = u
        if self._u_log:
            self._u_log[-1] = (self._u_log[-1][0], u)

    def command_acts_from(self, t: float) -> bool:
        """The last command reached the vehicle late: it acts from time ``t``, not from the time
        :meth:`command` planned it for (a step that overran its period, or a process stopped
        between its telemetry and its setpoint). Until then the command before it was in force, and
        the estimator and the onset isolator are driven with that one for the rows of the gap.
        Measured on the realistic plant before this existed: a companion stopped for 0.3 s between
        an ATTITUDE and its setpoint had its late command booked over the whole stop, the
        estimator explained the torque it had not predicted as motor faults (0.24 / 0.29 / 0.53 on
        three healthy motors) and the vehicle was lost. Only moves a command later; returns
        whether it moved it."""
        if not self._u_log or not t > self._u_log[-1][0]:
            return False
        self._u_log[-1] = (float(t), self._u_log[-1][1])
        return True

    def command(self, t: float, budget_ms: float | None = None, alerts: bool = True) -> StepOutput:
        """Plan at time t from the estimate predicted to t (after :meth:`observe`). ``alerts``
        False leaves the output's ``alerts`` empty, for a caller that asks :meth:`alerts` once its
        setpoint is out (the live loop: they do not change the command)."""
        return self._plan(t, self.predicted_state(t), self.flags, budget_ms, alerts)

    def step(self, t: float, y: np.ndarray | None = None, x_true: np.ndarray | None = None,
             theta_true: np.ndarray | None = None, budget_ms: float | None = None,
             vz: float | None = None) -> StepOutput:
        """One control period at time t. ``y`` is the 9-channel measurement (NaN = missing);
        ``vz`` the measured vertical velocity (as in :meth:`observe`)."""
        flags = np.zeros(NY, dtype=bool)
        if self.estimator is None:
            if x_true is None:
                raise ValueError("a pipeline without an estimator needs x_true (truth run)")
            self.x_hat = np.asarray(x_true, float)
            self.theta_hat = np.zeros(self.model.n_motors) if theta_true is None else np.asarray(theta_true, float)
            stopped = np.flatnonzero((self.theta_hat >= 0.99) & ~self.lost)
            if stopped.size:  # the true fault: a stopped rotor is known at once
                self.declare_lost(t, stopped)
        else:
            y = np.asarray(y, float)
            flags, r_diag = self.detector.screen(y, self.r_nominal)
            self.n_anomalies += int(flags.any())
            x_prev = self.x_hat
            x, th = self.estimator.step(y, self.u_applied, r_diag, vz=vz)
            self.x_hat, self.theta_hat = x, self._theta_flown(th)
            self._watch(t, y, x_prev, self.u_applied, vz)
            if self.t_est is not None:
                self.t_est = t
        return self._plan(t, self.x_hat, flags, budget_ms)

    #: Alerts a step can raise (the live app reports each when it appears): the estimator's fault
    #: estimate left [0, 1] (handed out clipped), or is not finite (the NMPC then flies its
    #: fallback), or the estimated faults leave no thrust combination that hovers (the NMPC still
    #: flies the best it can within the bounds).
    ALERTS = {"theta_out_of_range": "fault estimate outside [0, 1] (clipped)",
              "theta_nonfinite": "fault estimate not finite: fallback thrusts",
              "no_hover_margin": "the estimated motor faults leave no thrust that can hover",
              "rotor_lost": "a rotor is lost: flying on the rest, yaw given up"}

    def alerts(self, lost: bool | None = None) -> tuple[str, ...]:
        """The :attr:`ALERTS` that hold now (``lost``: whether a rotor is lost, if known)."""
        if lost is None:
            lost = self.any_lost
        out = ["rotor_lost"] if lost else []
        th_int = getattr(self.estimator, "theta_internal", None)
        if th_int is not None:
            lo, hi = float(th_int.min()), float(th_int.max())  # NaN or inf in either if anywhere
            if math.isfinite(lo) and math.isfinite(hi) and (lo < -0.05 or hi > 1.05):
                out.append("theta_out_of_range")
        th = self.theta_hat
        if not (math.isfinite(float(th.min())) and math.isfinite(float(th.max()))):
            out.append("theta_nonfinite")
        else:
            if self._margin_theta is None or np.max(np.abs(th - self._margin_theta)) > 0.01:
                self._margin_theta = th.copy()
                self._hover_gap = self.model.hover_allocation(th)[1]
            if self._hover_gap > 1e-3 * self.model.weight:
                out.append("no_hover_margin")
        return tuple(out)

    def _healthy_nmpc(self, t: float) -> None:
        """From ``lagging_start_s`` after the start on, the lag-aware NMPC of the healthy flight (if
        one is built: a vehicle whose motors lag), warm-started from the last command; before it,
        the configured NMPC with the start's tilt bound (``start_tilt_max_deg``)."""
        lag = self._nmpc_lagging
        if lag is None:
            return
        if self._t_start is None:
            self._t_start = t
        nominal = self._nmpc_nominal
        healthy = self.nmpc is nominal and not self.any_lost
        start = healthy and t - self._t_start < nominal.cfg.lagging_start_s
        # the figure-eight's start on the realistic plant flipped 5 of 86 healthy lemniscates with
        # the configured 50 deg, none of the same 86 with 25 (docs/rotor_loss.md); an opposite
        # pair lost later is flown by this NMPC with its configured bound
        tilt = nominal.cfg.start_tilt_max_deg if start else None
        if tilt != self._start_tilt:
            nominal.set_tilt_bound(tilt)
            self._start_tilt = tilt
        if healthy and not start:
            lag.reset(self.u_prev)
            self.nmpc = lag

    def _plan(self, t: float, x0: np.ndarray, flags: np.ndarray, budget_ms: float | None,
              alerts: bool = True) -> StepOutput:
        self._healthy_nmpc(t)
        c = self.nmpc.cfg
        ref = self.trajectory.horizon(t, self.model.dt, c.horizon_np, c.reference_preview)
        lost = self.any_lost
        if lost:  # yaw given up: asked only not to move from where it is
            ref = np.array(ref, float)
            ref[:, 0] = x0[PSI]
        res = self.nmpc.solve(x0, self.u_prev, self.theta_hat, ref, budget_ms,
                              disturbance=getattr(self.estimator, "disturbance", None),
                              u_now=getattr(self.estimator, "u_acting", None))
        if not res.usable:
            self.n_fallback += 1
        # (the solver's u is finite by contract; nan_to_num only where it is not, the same numbers)
        u = (res.u if np.isfinite(res.u).all() else np.nan_to_num(res.u, nan=0.0)).clip(self.model.u_min, self.model.u_max)
        move = u
        if res.usable and not lost and not self.on_ground:
            # no excitation on five rotors: the opposite rotor sits at its lower bound, so a clipped
            # multi-sine on it is a mean yaw torque (measured: the vehicle spun up to 0.9 rad/s);
            # none on the ground, where there is nothing to identify (set_ground_contact)
            u = (u + self.excite(t, self.theta_hat)).clip(self.model.u_min, self.model.u_max)
        if lost:
            u = np.where(self.lost, self.model.u_min, u)
            move = np.where(self.lost, self.model.u_min, move)
        # What the motors get is what the estimator is told. The reference of the NMPC's
        # input-rate terms is the applied command (``rate_reference: applied``; measured: the
        # NMPC's own move instead halved the excitation reaching the estimator, settled errors
        # 0.015 against 0.005) or the NMPC's own last move (``move``; measured with the true state
        # in hover: referencing the excited command makes the rate soft constraint, a max-norm of
        # 0.04 N per step, chase the multi-sine, and the commands chatter with 0.5 N std and drift
        # 0.8 N apart along the allocation's null space; from its own move they stay within the
        # excitation, 0.07 N std).
        self.u_applied = u
        self.u_prev = move if c.rate_reference == "move" else u
        self._u_log.append((t, u))
        return StepOutput(u=u, x_hat=x0, theta_hat=self.theta_hat, flags=flags, result=res,
                          alerts=self.alerts(lost) if alerts else ())


__all__ = ["FTCPipeline", "RotorLossPolicy", "PassThrough", "StepOutput", "Estimator", "Screen", "SolveStatus"]
