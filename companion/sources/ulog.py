"""PX4 flight logs (ULog) as the core's 9-channel measurement on the controller's time grid.

Reader: pyulog. Streams read, each with its own timestamps (microseconds since boot):

* attitude: ``vehicle_attitude`` quaternion ``q[0..3]`` = [w, x, y, z], the rotation of the FRD
  body relative to NED. :func:`companion.core.frames.quaternion_to_euler` gives PX4 roll, pitch,
  yaw (ZYX) and :func:`~companion.core.frames.frd_euler_to_core` the core's z-up phi, theta, psi
  (psi unwrapped to be continuous);
* body rates: ``vehicle_angular_velocity`` ``xyz[0..2]`` when the log has it, else the gyro of
  ``sensor_combined`` ``gyro_rad[0..2]`` (FRD, rad/s; :attr:`FlightLog.rate_source` says which).
  Each rate sample is converted to Euler-angle rates (phid, thetad, psid) with
  :func:`~companion.core.frames.body_to_euler_rates`, at the attitude of the latest attitude
  sample at or before it (FLU rates are (p, -q, -r) of FRD's);
* position: ``vehicle_local_position`` ``x, y, z`` (NED, m) -> core NWU by
  :func:`~companion.core.frames.ned_to_core`;
* motor outputs (optional): ``actuator_outputs`` ``output[i]`` (PWM microseconds as logged),
  ``noutputs`` outputs per sample.

Resampling (the way the live companion fuses irregular samples): the grid is ``t0 + k dt``
(``dt`` = the controller's 0.01 s) over the span every required stream covers; each sample is
placed at its own time, in the slot ``round((t - t0) / dt)``. A slot that receives a sample of a
stream holds that sample's channels; a slot that receives none holds NaN for them (the estimator
predicts a missing row, as :class:`companion.app.telemetry.MeasurementAssembler` leaves NaN for a
sample not new since the last step). When several samples of one stream fall into one slot (the
248 Hz gyro in a 100 Hz grid, or jitter) the newest wins, as the assembler hands out the latest
sample once; the others are counted (``collisions``). No interpolation, no hold: a channel is
only finite where a sample of its own was taken. A consumer that needs a value every step (the
ESN's input, the replay's state) holds the last one with :func:`zero_order_hold`.

Gaps: per stream, the nominal interval is the median time between consecutive samples; every
interval longer than ``gap_factor`` (default 1.5) times it is a gap, reported with its start (s
from the grid's start) and length (:attr:`FlightLog.gaps`, :meth:`FlightLog.gap_summary`).

Errors: :class:`ULogError` for a missing file, a file pyulog cannot parse (not a ULog, or
corrupt), a missing topic or field (named), and a log too short for what the caller needs (its
length and the length needed).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.core.frames import body_to_euler_rates, frd_euler_to_core, ned_to_core, quaternion_to_euler
from companion.core.model import MEAS_NAMES

DT = 0.01
GAP_FACTOR = 1.5
ATTITUDE = "vehicle_attitude"
RATES = ("vehicle_angular_velocity", "sensor_combined")
RATE_FIELDS = {"vehicle_angular_velocity": "xyz[{}]", "sensor_combined": "gyro_rad[{}]"}
POSITION = "vehicle_local_position"
OUTPUTS = "actuator_outputs"
#: The topics read, for a caller that trims a log (tests, replay).
TOPICS = (ATTITUDE, *RATES, POSITION, OUTPUTS)


class ULogError(ValueError):
    """A flight log cannot give what was asked of it; the message names the file and what is wrong."""


@dataclass
class Stream:
    """One stream's samples at their own times: ``t_s`` from the grid's start, ``values`` (n, k)."""

    topic: str
    t_s: np.ndarray
    values: np.ndarray
    channels: tuple[str, ...]


@dataclass
class FlightLog:
    """A ULog resampled to the controller grid. ``y`` (T, 9) in ``MEAS_NAMES`` order, NaN where
    the slot received no sample of that channel's stream; ``fresh`` = ``isfinite(y)``."""

    path: str
    dt: float
    t0_us: int  # autopilot time of grid slot 0
    t: np.ndarray  # (T,) s from t0
    y: np.ndarray  # (T, 9)
    streams: dict[str, Stream]
    rate_source: str
    gaps: dict[str, list[tuple[float, float]]]
    nominal_interval_s: dict[str, float]
    collisions: dict[str, int]
    params: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    motors: Stream | None = None  # actuator_outputs on their own times (not resampled)
    velocity: Stream | None = None  # vehicle_local_position vx, vy, vz (core frame), when logged

    @property
    def fresh(self) -> np.ndarray:
        return np.isfinite(self.y)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0]) if self.t.size else 0.0

    def gap_summary(self, max_listed: int = 20) -> dict:
        """Per stream: samples, nominal interval, gaps beyond ``gap_factor`` x nominal (count,
        longest, total, the first ``max_listed``), and per channel the share of empty grid slots."""
        out = {}
        for name, s in self.streams.items():
            g = self.gaps[name]
            out[name] = {"topic": s.topic, "samples": int(s.t_s.size),
                         "nominal_interval_ms": 1000.0 * self.nominal_interval_s[name],
                         "gaps": len(g), "longest_gap_ms": 1000.0 * max((d for _, d in g), default=0.0),
                         "gap_time_s": float(sum(d for _, d in g)),
                         "samples_in_shared_slot": self.collisions[name],
                         "first_gaps_s": [[round(a, 4), round(d, 4)] for a, d in g[:max_listed]]}
        out["empty_slots_fraction"] = dict(zip(MEAS_NAMES, (1.0 - self.fresh.mean(axis=0)).round(4).tolist()))
        return out


# --------------------------------------------------------------------------- pure helpers
def attitude_to_core(q: np.ndarray) -> np.ndarray:
    """(n, 4) quaternions [w, x, y, z] (FRD relative to NED) -> (n, 3) core phi, theta, psi,
    psi unwrapped (continuous across +-pi)."""
    q = np.asarray(q, dtype=float).reshape(-1, 4)
    out = np.empty((q.shape[0], 3))
    for i, qi in enumerate(q):
        out[i] = frd_euler_to_core(*quaternion_to_euler(qi / np.linalg.norm(qi)))
    if out.shape[0]:
        out[:, 2] = np.unwrap(out[:, 2])
    return out


def rates_to_core(t_rate: np.ndarray, pqr_frd: np.ndarray, t_att: np.ndarray, att_core: np.ndarray) -> np.ndarray:
    """Body rates (n, 3) FRD at times ``t_rate`` -> Euler-angle rates (phid, thetad, psid) of the
    core, each at the attitude of the latest attitude sample at or before it (the first one
    before the attitude stream starts)."""
    pqr = np.asarray(pqr_frd, dtype=float).reshape(-1, 3)
    idx = np.clip(np.searchsorted(t_att, t_rate, side="right") - 1, 0, len(t_att) - 1)
    out = np.empty_like(pqr)
    for i, (p, q, r) in enumerate(pqr):
        phi, theta = att_core[idx[i], 0], att_core[idx[i], 1]
        out[i] = body_to_euler_rates(phi, theta, p, -q, -r)
    return out


def place_on_grid(t_s: np.ndarray, values: np.ndarray, n_slots: int, dt: float) -> tuple[np.ndarray, int]:
    """Samples at times ``t_s`` (s from slot 0) into ``n_slots`` slots of ``dt``: slot
    round(t / dt); the newest sample wins a shared slot; slots without a sample are NaN. Samples
    outside the grid are ignored. Returns (grid (n_slots, k), samples that lost a shared slot)."""
    values = np.asarray(values, dtype=float).reshape(len(t_s), -1)
    grid = np.full((n_slots, values.shape[1]), np.nan)
    k = np.rint(np.asarray(t_s) / dt).astype(np.int64)
    ok = (k >= 0) & (k < n_slots)
    k, v = k[ok], values[ok]
    grid[k] = v  # in time order: a later sample overwrites an earlier one in the same slot
    return grid, int(ok.sum() - np.unique(k).size)


def find_gaps(t_s: np.ndarray, factor: float = GAP_FACTOR) -> tuple[float, list[tuple[float, float]]]:
    """(nominal interval = median spacing, [(start, length)] of every interval > factor x nominal)."""
    t_s = np.asarray(t_s, dtype=float)
    if t_s.size < 2:
        return float("nan"), []
    d = np.diff(t_s)
    nominal = float(np.median(d))
    big = np.flatnonzero(d > factor * nominal)
    return nominal, [(float(t_s[i]), float(d[i])) for i in big]


def zero_order_hold(Y: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Y with every non-fresh sample replaced by the latest fresh one of its channel (the first
    fresh one before any): the zero-order hold that a sample-and-hold input gives."""
    idx = np.where(F, np.arange(Y.shape[0])[:, None], 0)
    np.maximum.accumulate(idx, axis=0, out=idx)
    first = np.argmax(F, axis=0)
    idx = np.maximum(idx, np.where(np.arange(Y.shape[0])[:, None] < first, first, 0))
    return np.take_along_axis(Y, idx, axis=0)


# --------------------------------------------------------------------------- reading
def open_ulog(path: str | Path, topics=TOPICS):
    """Parse a ULog with pyulog (only ``topics``). :class:`ULogError` if it is missing or unreadable."""
    from pyulog import ULog

    path = Path(path)
    if not path.exists():
        raise ULogError(f"{path}: no such file")
    if not path.is_file():
        raise ULogError(f"{path}: not a file")
    try:
        return ULog(str(path), list(topics))
    except Exception as err:  # noqa: BLE001 - pyulog raises its own and struct/index errors on bad bytes
        raise ULogError(f"{path}: not a readable ULog file (pyulog: {type(err).__name__}: {err})") from None


def _topic(ulog, path, name: str):
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0:
            return d
    have = sorted({d.name for d in ulog.data_list})
    raise ULogError(f"{path}: topic '{name}' is not in the log (it has: {', '.join(have) or 'none of the topics read'})")


def _fields(path, d, names) -> np.ndarray:
    missing = [n for n in names if n not in d.data]
    if missing:
        raise ULogError(f"{path}: topic '{d.name}' has no field {', '.join(repr(m) for m in missing)}")
    return np.column_stack([np.asarray(d.data[n], dtype=float) for n in names])


def _times(path, d) -> np.ndarray:
    t = np.asarray(d.data["timestamp"], dtype=np.int64)
    if t.size < 2:
        raise ULogError(f"{path}: topic '{d.name}' has {t.size} sample(s); at least 2 are needed")
    return t


def load(path: str | Path, dt: float = DT, min_duration_s: float = 0.0, motors: bool = False,
         gap_factor: float = GAP_FACTOR) -> FlightLog:
    """Read a ULog and resample it to the ``dt`` grid (module docstring). ``min_duration_s``:
    the shortest span of common data the caller can use (:class:`ULogError` if shorter).
    ``motors``: also read ``actuator_outputs`` (required then)."""
    path = Path(path)
    ulog = open_ulog(path)
    att_d = _topic(ulog, path, ATTITUDE)
    t_att = _times(path, att_d)
    q = _fields(path, att_d, [f"q[{i}]" for i in range(4)])
    rate_d = None
    for name in RATES:
        if any(d.name == name for d in ulog.data_list):
            rate_d = _topic(ulog, path, name)
            break
    if rate_d is None:
        have = sorted({d.name for d in ulog.data_list})
        raise ULogError(f"{path}: no body rates: neither '{RATES[0]}' nor '{RATES[1]}' is in the log "
                        f"(it has: {', '.join(have) or 'none of the topics read'})")
    t_rate = _times(path, rate_d)
    pqr = _fields(path, rate_d, [RATE_FIELDS[rate_d.name].format(i) for i in range(3)])
    pos_d = _topic(ulog, path, POSITION)
    t_pos = _times(path, pos_d)
    ned = _fields(path, pos_d, ["x", "y", "z"])
    vel_ned = _fields(path, pos_d, ["vx", "vy", "vz"]) if all(k in pos_d.data for k in ("vx", "vy", "vz")) else None
    mot = None
    if motors:
        out_d = _topic(ulog, path, OUTPUTS)
        t_out = _times(path, out_d)
        n_out = _fields(path, out_d, ["noutputs"])[:, 0]
        n = int(np.max(n_out)) if n_out.size else 0
        pwm = _fields(path, out_d, [f"output[{i}]" for i in range(max(n, 1))])
        mot = (t_out, pwm)

    t0 = int(max(t_att[0], t_rate[0], t_pos[0]))
    t1 = int(min(t_att[-1], t_rate[-1], t_pos[-1]))
    span = (t1 - t0) / 1e6
    if span < max(min_duration_s, 2 * dt):
        raise ULogError(f"{path}: attitude, rates and position overlap for {max(span, 0.0):.2f} s "
                        f"(attitude {(t_att[-1] - t_att[0]) / 1e6:.2f} s, rates {(t_rate[-1] - t_rate[0]) / 1e6:.2f} s, "
                        f"position {(t_pos[-1] - t_pos[0]) / 1e6:.2f} s); at least {max(min_duration_s, 2 * dt):.2f} s "
                        "are needed")
    n_slots = int(np.floor(span / dt + 1e-9)) + 1
    sec = lambda t: (np.asarray(t, dtype=np.int64) - t0) / 1e6  # noqa: E731

    att_core = attitude_to_core(q)
    rates_core = rates_to_core(sec(t_rate), pqr, sec(t_att), att_core)
    pos_core = ned_to_core(ned).reshape(-1, 3)
    streams = {"attitude": Stream(ATTITUDE, sec(t_att), att_core, ("phi", "theta", "psi")),
               "rates": Stream(rate_d.name, sec(t_rate), rates_core, ("phid", "thetad", "psid")),
               "position": Stream(POSITION, sec(t_pos), pos_core, ("x", "y", "z"))}
    y = np.full((n_slots, 9), np.nan)
    cols = {"attitude": [0, 2, 4], "rates": [1, 3, 5], "position": [6, 7, 8]}
    collisions, gaps, nominal = {}, {}, {}
    for name, s in streams.items():
        g, lost = place_on_grid(s.t_s, s.values, n_slots, dt)
        y[:, cols[name]] = g
        collisions[name] = lost
        nominal[name], gaps[name] = find_gaps(s.t_s, gap_factor)
    velocity = None if vel_ned is None else Stream(POSITION, sec(t_pos), ned_to_core(vel_ned).reshape(-1, 3),
                                                   ("vx", "vy", "vz"))
    motors_stream = None
    if mot is not None:
        motors_stream = Stream(OUTPUTS, sec(mot[0]), mot[1], tuple(f"output[{i}]" for i in range(mot[1].shape[1])))
    params = dict(ulog.initial_parameters)
    info = {"sys_name": ulog.msg_info_dict.get("sys_name"), "ver_hw": ulog.msg_info_dict.get("ver_hw"),
            "ver_sw": ulog.msg_info_dict.get("ver_sw"), "log_duration_s": (ulog.last_timestamp - ulog.start_timestamp) / 1e6,
            "gap_factor": gap_factor}
    return FlightLog(str(path), dt, t0, np.arange(n_slots) * dt, y, streams, rate_d.name, gaps, nominal,
                     collisions, params, info, motors_stream, velocity)



def trim(src: str | Path, dst: str | Path, start_s: float = 0.0, length_s: float = 12.0,
         topics=TOPICS, margin_s: float = 0.2) -> Path:
    """Write a smaller ULog: only ``topics``, and only the samples from ``start_s`` to
    ``start_s + length_s`` after the first instant that attitude, rates and position all cover
    (plus ``margin_s`` before, so every stream has a sample at the window's start). Parameters
    and the format definitions are kept (pyulog's ``ULog.write_ulog``)."""
    ulog = open_ulog(src, topics)
    firsts = [d.data["timestamp"][0] for d in ulog.data_list if d.name in (ATTITUDE, *RATES, POSITION)]
    if not firsts:
        raise ULogError(f"{src}: none of {ATTITUDE}, {', '.join(RATES)}, {POSITION} is in the log")
    t0 = int(max(firsts) + start_s * 1e6)
    t1 = int(t0 + length_s * 1e6)
    for d in ulog.data_list:
        t = d.data["timestamp"]
        keep = (t >= t0 - margin_s * 1e6) & (t <= t1)
        for k in list(d.data):
            d.data[k] = d.data[k][keep]
    ulog._logged_messages = [m for m in ulog.logged_messages if t0 <= m.timestamp <= t1]
    dst = Path(dst)
    ulog.write_ulog(str(dst))
    return dst


__all__ = ["ULogError", "FlightLog", "Stream", "load", "open_ulog", "attitude_to_core", "rates_to_core",
           "place_on_grid", "find_gaps", "zero_order_hold", "trim", "TOPICS", "DT"]
