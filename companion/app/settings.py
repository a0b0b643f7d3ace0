"""``configs/companion.yaml`` as a frozen, validated config (:class:`CompanionConfig`)."""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator
from pymavlink.dialects.v20 import common as mavlink

from companion.base.config import ConfigError, NonNegFloat, PosFloat, Frozen

#: the messages whose rate the config may set, with their message ids (SET_MESSAGE_INTERVAL param 1)
STREAM_IDS = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in (
    "HEARTBEAT", "SYS_STATUS", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
    "HIGHRES_IMU", "ALTITUDE", "EXTENDED_SYS_STATE", "ODOMETRY", "TIMESYNC", "BATTERY_STATUS")}


class Target(Frozen):
    sysid: int = Field(1, ge=1, le=255)
    compid: int = Field(1, ge=0, le=255)


class ThrustCurve(Frozen):
    """PX4's THR_MDL_FAC thrust model: F = min + (max - min) ((1 - k) c + k c^2), c in [0, 1]."""

    min_n: NonNegFloat = 0.0
    max_n: PosFloat = 8.0
    k: float = Field(0.0, ge=0.0, le=1.0)


class Sequence(Frozen):
    prestream_s: NonNegFloat = 0.5
    idle_control: float = Field(0.0, ge=0.0, le=0.3)
    takeoff_speed_mps: PosFloat = 0.5
    takeoff_min_s: PosFloat = 2.0
    settle_s: NonNegFloat = 2.0
    land_speed_mps: PosFloat = 0.5
    land_below_m: NonNegFloat = 0.15
    landed_z_m: PosFloat = 0.06
    landed_hold_s: NonNegFloat = 0.5
    duration_s: PosFloat | None = None


class Failsafe(Frozen):
    stale_s: PosFloat = 0.1
    hold_s: NonNegFloat = 0.5
    link_lost_s: PosFloat = 1.0
    takeover_wait_s: PosFloat = 30.0
    on_signal: Literal["land", "hold"] = "land"
    max_position_error_m: PosFloat = 5.0
    max_tilt_deg: PosFloat = Field(70.0, le=89.0)
    # a rotor declared lost: hold the position for this long on the rotors left, then land
    rotor_loss_land_after_s: NonNegFloat = 5.0


class RatesSettings(Frozen):
    """``--output rates``: the autopilot's rate loop, so the rate setpoint reproduces the NMPC's
    torques (sim-bridge: MC_RATE_K = 20 1/s at dt 0.01 s -> lead 5)."""

    lead: float = Field(5.0, ge=1.0, le=50.0)
    # the autopilot's rate loop and motors act this much after a setpoint is sent: the NMPC plans
    # from the state predicted that far ahead, with the commands already sent (0: sim-bridge, whose
    # loop acts on the next step; PX4 SIH tracks a rate setpoint about 60 ms late, SIH_T_TAU 50 ms)
    delay_ms: float = Field(0.0, ge=0.0, le=200.0)
    # The autopilot allocates the thrusts (its pseudo-inverse, its saturation): the companion does
    # not know each motor's thrust, so per-motor fault estimation is off by default (measured: the
    # AEKF's estimate runs away within 0.5 s of takeoff, the EKF hovers within 2 cm).
    estimator: Literal["ekf", "aekf"] = "ekf"


class MotorsSettings(Frozen):
    """``--output motors``: the per-motor thrust setpoints go to the motors through the link, the
    autopilot's MAVLink receiver and its output driver."""

    # the motors take a setpoint this much after it is sent (the link's one-way delay and the
    # autopilot's path to its outputs; the motors' own lag is the estimator's, on the rotor-level
    # presets): the NMPC plans from the state predicted that far ahead, with the commands already
    # sent (0: sim-bridge in lockstep, whose plant takes the setpoint on its next step)
    delay_ms: float = Field(0.0, ge=0.0, le=200.0)


class Deadline(Frozen):
    margin_ms: NonNegFloat = 3.0


class Report(Frozen):
    fault_hz: PosFloat = 5.0
    fault_threshold: float = Field(0.1, gt=0.0, le=1.0)
    anomaly_statustext_s: PosFloat = 1.0


class LogSettings(Frozen):
    dir: str = "out/companion"
    flush_s: PosFloat = 0.2
    health_s: PosFloat = 60.0  # a ``health`` record (RSS, solve times, covariances) per this much flight time
    cov_check_every: int = Field(100, ge=1)  # estimator covariance check period [control steps]


class Security(Frozen):
    """MAVLink 2 signing and the sender allowlist (docs/reliability.md). The key itself is never
    here: a file path (mode 0600) or the name of an environment variable."""

    signing_key_file: str | None = None
    signing_key_env: str | None = None
    allow: list[str] = []  # "SYS:COMP" entries the companion listens to; empty = the target autopilot only

    @field_validator("allow")
    @classmethod
    def _entries(cls, v: list[str]) -> list[str]:
        from companion.base.security import Allowlist

        Allowlist.parse(v)  # raises ValueError with the bad entry
        return v


class TelemetrySettings(Frozen):
    """Fusion of time-stamped samples in real time (lockstep fuses every row at once)."""

    fusion_lag_min_ms: NonNegFloat = 2.0  # an incomplete row waits at least this long
    fusion_lag_max_ms: PosFloat = 40.0  # ... and at most this long
    fusion_lag_margin_ms: NonNegFloat = 1.0  # added to the link's 95th-percentile delay spread
    # TIMESYNC requests per second in real time, whose round trips give the link's one-way delay
    # (the samples' stamps alone read a constant delay as a clock offset); 0: none, the delay
    # taken as 0. PX4 and sim-bridge answer them
    timesync_hz: float = Field(10.0, ge=0.0, le=50.0)
    # how far the autopilot clock's rate may be from the wall's and still be followed (real time):
    # a real autopilot keeps the wall's pace to parts per million, and a growing link delay (a
    # queue filling) must not pass for a slow clock; PX4 SITL in lockstep with its simulator ran
    # at 0.88 of the wall on a loaded host, so its configs allow more
    clock_rate_tolerance: float = Field(0.05, gt=0.0, lt=0.5)


#: with busy_wait under SCHED_FIFO, the share of each period the loop sleeps after its step (by
#: default; at least this when set): the kernel's real-time throttling allows 95 % of each second
BUSY_REST_FIFO = 0.1


def busy_rest_s(cfg: "CompanionConfig", fifo: bool) -> float:
    """How long the loop sleeps after each step before it polls without sleeping [s]: the
    configured ``busy_wait_rest_ms``, or by default none at normal priority and
    :data:`BUSY_REST_FIFO` of the period under SCHED_FIFO (``fifo``: granted); 0 without busy_wait
    (the loop then sleeps until its trigger anyway)."""
    if not cfg.busy_wait:
        return 0.0
    if cfg.busy_wait_rest_ms is not None:
        return cfg.busy_wait_rest_ms / 1000.0
    return cfg.busy_rest_fifo_s if fifo else 0.0


class CompanionConfig(Frozen):
    connect: str = "udpin:0.0.0.0:14540"
    # udpin only: HOST:PORT to write to until the autopilot is heard from (PX4 SITL instance N >= 10
    # sends its onboard link to 14549 until a partner greets its local port 127.0.0.1:14580+N)
    greet: str | None = None
    output: Literal["motors", "rates"] = "motors"
    clock: Literal["lockstep", "realtime", "auto"] = "auto"
    rate_hz: PosFloat = Field(100.0, le=1000.0)
    rt_priority: int = Field(0, ge=0, le=99)
    # between steps, poll the link without sleeping (the core hardly idles: a whole core for the
    # loop, with --pin). docs/performance.md, "Waiting without sleeping"
    busy_wait: bool = False
    # with busy_wait: how long the loop sleeps after each step before it polls [ms]; None: none at
    # normal priority, a tenth of the period under SCHED_FIFO, whose processes the kernel stops once
    # they have run 95 % of a second (its real-time throttling, sched_rt_runtime_us)
    busy_wait_rest_ms: NonNegFloat | None = None
    # the CPU cores the process may run on (os.sched_setaffinity; empty: all). docs/performance.md
    cpus: list[Annotated[int, Field(ge=0, le=1023)]] = Field(default_factory=list)
    estimator: Literal["ekf", "aekf"] = "aekf"
    anomaly: Literal["esn", "lpf", "none"] = "esn"
    sysid: int = Field(1, ge=1, le=255)
    compid: int = Field(mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, ge=1, le=255)
    target: Target = Target()
    heartbeat_timeout_s: PosFloat = 10.0
    streams_timeout_s: PosFloat = 5.0
    # a booting autopilot (HEARTBEAT system_status UNINIT/BOOT: PX4 until its preflight checks pass,
    # tens of seconds after boot, without ATTITUDE until its estimator has settled) is waited for this
    # long, for its streams and then for it to be ready to arm (system_status STANDBY)
    ready_timeout_s: PosFloat = 90.0
    command_timeout_s: PosFloat = 0.5
    command_retries: int = Field(4, ge=0, le=50)
    streams_hz: dict[str, float] = {"ATTITUDE": 100.0, "LOCAL_POSITION_NED": 50.0}
    stream_min_fraction: float = Field(0.5, gt=0.0, le=1.0)
    # how long the streams' rates are counted once each has arrived (a slow one is reported); half a
    # second counts 50 ATTITUDEs and 25 positions at the rates asked, and is most of a warm start's
    # time to ready (docs/performance.md, "Start-up")
    streams_check_s: float = Field(0.5, gt=0.0, le=10.0)
    thrust_curve: ThrustCurve = ThrustCurve()
    sequence: Sequence = Sequence()
    failsafe: Failsafe = Failsafe()
    telemetry: TelemetrySettings = TelemetrySettings()
    rates: RatesSettings = RatesSettings()
    motors: MotorsSettings = MotorsSettings()
    deadline: Deadline = Deadline()
    report: Report = Report()
    log: LogSettings = LogSettings()
    security: Security = Security()

    @field_validator("greet")
    @classmethod
    def _hostport(cls, v: str | None) -> str | None:
        if v is None:
            return v
        host, sep, port = v.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"expected HOST:PORT with a port in 1..65535 (e.g. 127.0.0.1:14600), got {v!r}")
        return v

    @model_validator(mode="after")
    def _greet_udpin(self) -> "CompanionConfig":
        if self.greet is not None and not self.connect.startswith("udpin:"):
            raise ValueError(f"greet ({self.greet}) only applies to a udpin: connection, not {self.connect!r}")
        return self

    @model_validator(mode="after")
    def _busy_wait_rests_under_fifo(self) -> "CompanionConfig":
        rest, floor = self.busy_wait_rest_ms, self.busy_rest_fifo_s * 1000.0
        if self.busy_wait and self.rt_priority > 0 and rest is not None and rest < floor:
            raise ValueError(f"busy_wait_rest_ms {rest:g} with rt_priority {self.rt_priority}: under SCHED_FIFO "
                             f"the loop must sleep at least a tenth of each period ({floor:g} ms at "
                             f"{self.rate_hz:g} Hz), or the kernel's real-time throttling stops it for the rest "
                             "of each second once it has run 95 % of it (measured: 1-4 missed steps per 2 660 "
                             "with 0.5 ms at 100 Hz); leave it unset for that tenth")
        return self

    @field_validator("streams_hz")
    @classmethod
    def _known_streams(cls, v: dict[str, float]) -> dict[str, float]:
        for name, hz in v.items():
            if name not in STREAM_IDS:
                raise ValueError(f"unknown stream {name!r} (have {sorted(STREAM_IDS)})")
            if not (hz == -1 or hz >= 0):
                raise ValueError(f"stream {name}: rate must be >= 0 Hz or -1 (off), got {hz}")
        for need in ("ATTITUDE", "LOCAL_POSITION_NED"):
            if v.get(need, 0) == -1:
                raise ValueError(f"stream {need} is needed by the estimator and cannot be off")
        return v

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def busy_rest_fifo_s(self) -> float:
        """busy_wait under SCHED_FIFO: the rest after each step by default, and the least allowed
        (:data:`BUSY_REST_FIFO` of the period) [s]."""
        return BUSY_REST_FIFO * self.period_s


__all__ = ["BUSY_REST_FIFO", "CompanionConfig", "ConfigError", "STREAM_IDS", "busy_rest_s"]
