"""Real PX4 v1.13.3 without lockstep on ``sim-bridge --px4-sim --px4-realtime``: the per-motor bench.

:class:`V113Bench` starts the simulator (with its wall-clock timing log and ground truth) and PX4
(``bin-nolockstep``, typhoon_h480 Hexa X), sets the no-RC parameters and loads the six-motor
pass-through mixer of docs/px4.md; everything it starts is stopped by its pid. The functions below
read a flight's logs: the companion's ``link.tlog`` (every packet both ways, stamped with the wall
clock), the simulator's timing log (the wall time of each plant step and of each
HIL_ACTUATOR_CONTROLS received) and its ground truth, and give

- the command path's latency: a SET_ACTUATOR_CONTROL_TARGET sent -> the first HIL_ACTUATOR_CONTROLS
  that carries the same six controls, received by the simulator;
- the telemetry path's latency: the plant's state at a wall time -> PX4's ATTITUDE /
  LOCAL_POSITION_NED received by the companion that reflects it (EKF2's own delay included), by
  the lag that best aligns the received angles / velocities with the truth;
- the plant's truth at each companion row, in PX4's local frame (PX4's clock is not the plant's
  without lockstep: both are put on the wall clock).

Used by ``tests/test_px4_hil.py`` (v113) and ``benchmarks/px4_latency.py``.
"""
from __future__ import annotations

import csv
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from tests.harness.px4sitl import PX4_ROOT, REPO, PX4Sitl, firmware_or_skip

V113 = PX4_ROOT / "v1.13.3"
PASS6_MIXER = "".join(f"M: 1\nS: 0 {i}  20000  20000 -10000 -10000  10000\n" for i in range(6))  # 0..1 -> -1..1
NO_RC = (("NAV_RCL_ACT", 0), ("COM_RCL_EXCEPT", 4), ("COM_DISARM_PRFLT", -1))


def gps_delay_ms(plant: str) -> float:
    """The delay of the simulator's GPS (HIL_GPS carries the plant's sensed position and velocity),
    for EKF2_GPS_DELAY. PX4's default, 110 ms, is a real receiver's; with it EKF2 fuses our GPS as
    100 ms older than it is and its horizontal position runs 20-30 % ahead of the truth (docs/px4.md)."""
    from companion.base.config import load

    sens = load("plant", plant).preset.sensors
    return 1000.0 * max(sens.position.delay_s, sens.velocity.delay_s)
STEP_S = 0.004  # the simulator's plant step (HilSettings.dt_s)


def read_csv(path) -> dict[str, np.ndarray]:
    with open(path) as fh:
        r = csv.reader(fh)
        head = next(r)
        rows = [[float(v) for v in row] for row in r if len(row) == len(head)]
    a = np.array(rows, float).reshape(-1, len(head))
    return {k: a[:, i] for i, k in enumerate(head)}


def read_timing(path) -> tuple[dict, dict]:
    """(steps: wall_s, t_s; rx: wall_s, t_s, c (n, 6)) from the simulator's ``--px4-timing-log``."""
    steps, rx = [], []
    with open(path) as fh:
        r = csv.reader(fh)
        head = next(r)
        n = len(head) - 3
        for row in r:
            if row and row[0] == "step" and len(row) == 3:
                steps.append((float(row[1]), float(row[2])))
            elif row and row[0] == "rx" and len(row) == 3 + n:
                rx.append([float(v) for v in row[1:]])
    s = np.array(steps, float).reshape(-1, 2)
    x = np.array(rx, float).reshape(-1, 2 + n)
    return {"wall_s": s[:, 0], "t_s": s[:, 1]}, {"wall_s": x[:, 0], "t_s": x[:, 1], "c": x[:, 2:]}


def read_tlog(path, px4_sysid: int) -> dict:
    """The companion's tlog: its SET_ACTUATOR_CONTROL_TARGETs (wall time, six controls) and PX4's
    ATTITUDE (wall, time_boot_ms, roll, pitch, yaw, rollspeed, pitchspeed, yawspeed) and
    LOCAL_POSITION_NED (wall, time_boot_ms, x, y, z, vx, vy, vz)."""
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(path), dialect="common")
    sent, att, pos = [], [], []
    while True:
        m = mlog.recv_match(type=["SET_ACTUATOR_CONTROL_TARGET", "ATTITUDE", "LOCAL_POSITION_NED"])
        if m is None:
            break
        t = m.get_type()
        w = float(m._timestamp)
        if t == "SET_ACTUATOR_CONTROL_TARGET":
            sent.append([w, *m.controls[:6]])
        elif m.get_srcSystem() != px4_sysid:
            continue
        elif t == "ATTITUDE":
            att.append([w, m.time_boot_ms, m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed])
        else:
            pos.append([w, m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz])
    return {"sent": np.array(sent, float).reshape(-1, 7), "att": np.array(att, float).reshape(-1, 8),
            "pos": np.array(pos, float).reshape(-1, 8)}


def command_latency(sent: np.ndarray, rx: dict, tol: float = 0.0015, distinct: float = 0.005,
                    window_s: float = 0.5) -> np.ndarray:
    """Seconds from each distinct SET_ACTUATOR_CONTROL_TARGET sent to the first HIL_ACTUATOR_CONTROLS
    the simulator received with the same six controls (each within ``tol``: PX4's PWM is whole
    microseconds, 0.001 of the range). Only vectors that differ by ``distinct`` from each of the five
    sent before them count (a repeat would match the earlier one's delivery); vectors PX4 replaced
    before they reached its outputs have no match and are left out."""
    ws, u = sent[:, 0], sent[:, 1:7]
    wr, c = rx["wall_s"], rx["c"][:, :6]
    out = []
    for i in range(5, len(ws)):
        if np.abs(u[i - 5:i] - u[i]).max(axis=1).min() < distinct or u[i].max() < 0.05:
            continue
        j0, j1 = np.searchsorted(wr, ws[i]), np.searchsorted(wr, ws[i] + window_s)
        hit = np.nonzero(np.abs(c[j0:j1] - u[i]).max(axis=1) < tol)[0]
        if hit.size:
            out.append(wr[j0 + hit[0]] - ws[i])
    return np.array(out, float)


def truth_on_wall(truth: dict, steps: dict) -> np.ndarray:
    """The wall time of each ground-truth row (the plant time of a step -> the wall time it was taken)."""
    return np.interp(truth["t_s"], steps["t_s"], steps["wall_s"])


def px4_wall_offset(att: np.ndarray) -> float:
    """PX4's clock on the wall: wall = time_boot_ms / 1000 + offset (PX4 SITL without lockstep runs
    on the host's monotonic clock; the least-delayed ATTITUDE gives the offset, within the
    loopback's fraction of a millisecond)."""
    return float(np.min(att[:, 0] - att[:, 1] / 1000.0))


def best_lag(t_sig: np.ndarray, sig: np.ndarray, t_ref: np.ndarray, ref: np.ndarray,
             lags_s=np.arange(-0.05, 0.3001, 0.001)) -> tuple[float, float]:
    """The lag L [s] for which ref(t - L) best matches sig(t) (least mean square after removing
    the mean difference: a constant estimator bias does not move it); (L, rms at L)."""
    best = (np.nan, np.inf)
    for lag in lags_s:
        r = np.interp(t_sig - lag, t_ref, ref)
        d = sig - r
        e = float(np.sqrt(np.mean((d - d.mean()) ** 2)))
        if e < best[1]:
            best = (float(lag), e)
    return best


def telemetry_latency(tl: dict, truth: dict, steps: dict, t_from: float, t_to: float) -> dict:
    """How late PX4's telemetry is against the plant, over the wall-time window [t_from, t_to]:
    for ATTITUDE (roll, pitch, rollspeed, pitchspeed) and LOCAL_POSITION_NED (N, E and their
    velocities), the lag [ms] that best aligns the values with the plant's truth, once on the
    companion's receipt time (the whole telemetry path) and once on PX4's own stamp put on the wall
    clock (what the companion's estimator fuses them at: the plant's sensor delay and EKF2's)."""
    tw = truth_on_wall(truth, steps)
    qw, qx, qy, qz = (truth[k] for k in ("qw", "qx", "qy", "qz"))
    roll = np.arctan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx ** 2 + qy ** 2))
    pitch = np.arcsin(np.clip(2 * (qw * qy - qz * qx), -1, 1))
    off = px4_wall_offset(tl["att"])
    out = {}
    for name, rows, col, ref in (("roll", tl["att"], 2, roll), ("pitch", tl["att"], 3, pitch),
                                 ("rollspeed", tl["att"], 5, truth["p"]), ("pitchspeed", tl["att"], 6, truth["q"]),
                                 ("pN", tl["pos"], 2, truth["pN"]), ("pE", tl["pos"], 3, truth["pE"]),
                                 ("vN", tl["pos"], 5, truth["vN"]), ("vE", tl["pos"], 6, truth["vE"])):
        r = rows[(rows[:, 0] >= t_from) & (rows[:, 0] <= t_to)]
        if len(r) < 50:
            continue
        lag_rx, rms = best_lag(r[:, 0], r[:, col], tw, ref)
        lag_st, _ = best_lag(r[:, 1] / 1000.0 + off, r[:, col], tw, ref)
        out[name] = {"receipt_lag_ms": round(lag_rx * 1000, 1), "stamp_lag_ms": round(lag_st * 1000, 1),
                     "rms": round(rms, 5), "signal_std": round(float(np.std(r[:, col])), 5), "samples": int(len(r))}
    for name, rows in (("attitude", tl["att"]), ("local_position", tl["pos"])):
        d = rows[:, 0] - rows[:, 1] / 1000.0 - off
        out[f"{name}_stamp_to_receipt_ms"] = {"median": round(float(np.median(d)) * 1000, 2),
                                              "p95": round(float(np.percentile(d, 95)) * 1000, 2)}
    return out


def flight_window(truth: dict, steps: dict, after_arm_s: float = 1.0, max_tilt_deg: float = 25.0):
    """Wall-time window of the flight for the lag fits: from ``after_arm_s`` after arming to the end
    of the armed rows or the first tilt beyond ``max_tilt_deg`` (a flip wraps the angles)."""
    tw = truth_on_wall(truth, steps)
    armed = truth["armed"] > 0
    if not armed.any():
        return None
    qx, qy = truth["qx"], truth["qy"]
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (qx ** 2 + qy ** 2), -1, 1)))
    w0 = tw[armed][0] + after_arm_s
    bad = np.nonzero((tilt > max_tilt_deg) & (tw > w0))[0]
    w1 = tw[bad[0]] if len(bad) else tw[armed][-1]
    return (w0, w1) if w1 > w0 + 2.0 else None


def in_local_frame(truth: dict, t_truth: np.ndarray, t_rows: np.ndarray, a: dict) -> tuple[np.ndarray, np.ndarray]:
    """The plant's true position at each companion log row (``t_rows`` on the clock of ``t_truth``,
    the truth's row times), in PX4's local frame: core axes (x north, y west, z up), shifted by the
    datum of EKF2's local frame, which is where EKF2 stood when it set its origin at boot, not always
    the ground: in 2 of 8 lockstep flights it set it 0.6-0.8 m above (vehicle_local_position.ref_alt
    488.59 m with the vehicle at 488.0; EKF2's height ran down at 1.3 m/s for its first second). The
    datum is the mean of (PX4's estimate - truth) on the ground before takeoff; EKF2's error relative
    to it stays within a few centimetres in flight. Returns (position, datum offset)."""
    tn, te, td = (np.interp(t_rows, t_truth, truth[k]) for k in ("pN", "pE", "pD"))
    xyz = np.column_stack([tn, -te, -td])
    meas = np.column_stack([a["y_x"], a["y_y"], a["y_z"]])
    up = np.nonzero(td < -0.02)[0]
    before = np.arange(len(td)) < (up[0] if len(up) else len(td))
    ground = before & np.all(np.isfinite(meas), axis=1)
    # a few rows are enough (EKF2's error on the ground is a few centimetres); under load the
    # companion logged as few as 3 with a position between arming and the liftoff
    if ground.sum() < 2:
        raise AssertionError(f"only {ground.sum()} rows with PX4's position before takeoff: no datum")
    datum = np.mean((meas - xyz)[ground], axis=0)
    return xyz + datum, datum


def truth_on_log(truth: dict, steps: dict, att: np.ndarray, a: dict) -> tuple[np.ndarray, np.ndarray]:
    """:func:`in_local_frame` without lockstep: the row's autopilot time goes to the wall through
    :func:`px4_wall_offset`, the wall to the plant through the simulator's timing log."""
    return in_local_frame(truth, truth_on_wall(truth, steps), a["t_boot_ms"] / 1000.0 + px4_wall_offset(att), a)


class Bench:
    """sim-bridge --px4-sim and a PX4 SITL on top of it, both started here and stopped by pid; the
    simulator's log, ground truth and PX4's ULog (kept as evidence) in ``tmp``."""

    def __init__(self, tmp: Path, px4: PX4Sitl):
        self.tmp = Path(tmp)
        self.truth_path = self.tmp / "truth.csv"
        self.sim_log = self.tmp / "px4sim.log"
        self.sim = None
        self._sim_fh = None
        self.px4 = px4

    def start_sim(self, args: list[str]) -> None:
        """Start ``python -m sim_bridge --px4-sim ...args`` and wait until it listens for PX4."""
        self._sim_fh = open(self.sim_log, "w")
        self.sim = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--px4-sim", *args], cwd=REPO,
                                    stdout=self._sim_fh, stderr=subprocess.STDOUT)
        t_end = time.monotonic() + 60
        while b"waiting for PX4" not in self.sim_log.read_bytes():
            if self.sim.poll() is not None or time.monotonic() > t_end:
                raise AssertionError(f"sim-bridge --px4-sim did not start listening:\n{self.sim_log.read_text()}")
            time.sleep(0.1)

    def seen(self) -> str:
        sim = self.sim_log.read_text()[-1500:] if self.sim_log.exists() else ""
        return f"--- px4sim log (tail)\n{sim}\n--- PX4 console (tail)\n{self.px4.console_tail(30)}"

    def truth(self) -> dict:
        return read_csv(self.truth_path)

    def stop(self) -> None:
        import shutil

        for f in (self.px4.tmp / "work" / "log").glob("*/*.ulg"):  # PX4's own flight log, kept as evidence
            shutil.copy2(f, self.tmp / f.name)
        self.px4.stop()
        if self.sim is not None and self.sim.poll() is None:
            self.sim.send_signal(signal.SIGTERM)
            try:
                self.sim.wait(15)
            except subprocess.TimeoutExpired:
                self.sim.kill()
                self.sim.wait(5)
        if self._sim_fh is not None:
            self._sim_fh.close()
            self._sim_fh = None


class V113Bench(Bench):
    """sim-bridge --px4-sim --px4-realtime and PX4 v1.13.3 (bin-nolockstep) with the pass-through
    mixer. ``plant``: realistic | matched; ``scenario`` gives the simulator its fault schedule (times
    from PX4's arming); ``params`` are PX4 parameters set after boot (EKF2_GPS_DELAY defaults to the
    simulator's GPS delay, :func:`gps_delay_ms`)."""

    def __init__(self, tmp: Path, instance: int, plant: str = "realistic", scenario: str | None = None,
                 wind: str = "calm", params: dict | None = None):
        super().__init__(tmp, PX4Sitl(instance, mode="hexa", firmware=V113, bin_dir="bin-nolockstep",
                                      env={"PX4_FLAVOUR": "nolockstep"}))
        self.instance, self.plant, self.scenario, self.wind = instance, plant, scenario, wind
        self.params = {"EKF2_GPS_DELAY": round(gps_delay_ms(plant), 1), **(params or {})}
        self.timing_path = self.tmp / "timing.csv"
        self.mixer_answer = None

    def start(self) -> "V113Bench":
        firmware_or_skip(V113, "bin-nolockstep")
        args = ["--px4-realtime", "--instance", str(self.instance), "--plant", self.plant, "--wind", self.wind,
                "--ground-truth", str(self.truth_path), "--px4-timing-log", str(self.timing_path),
                "--stats-json", str(self.tmp / "px4sim_stats.json"), "-v"]
        if self.scenario:
            args += ["--scenario", self.scenario]
        try:
            self.start_sim(args)
            self.px4.start()
            for name, value in (*NO_RC, *self.params.items()):
                self.px4.set_param(name, value)
            mix = self.tmp / "pass6.main.mix"
            mix.write_text(PASS6_MIXER)
            self.mixer_answer = self.px4.module("mixer", "load", "/dev/pwm_output0", str(mix))
        except BaseException:
            self.stop()
            raise
        return self

    def companion_args(self, config, scenario: str, out: Path, *extra: str) -> list[str]:
        px4 = self.px4
        return [sys.executable, "-m", "companion", "run", "--config", str(config), "--scenario", scenario,
                "--output", "motors", "--connect", px4.connect, "--greet", px4.greet,
                "--target", f"{px4.sysid}:1", "--out", str(out), *extra]


def flight_figures(bench: "V113Bench", out: Path, tl: dict, steps: dict) -> dict:
    """One bench flight's figures from its logs: the plant's truth against the reference in PX4's
    local frame (RMSE by phase, and before / after the simulator's first motor fault), the largest
    tilt (after the fault too), landed and disarmed, the roll's dominant frequency and spread.
    ``tl``: :func:`read_tlog` of the companion's tlog; ``steps``: :func:`read_timing`."""
    from companion.app.logs import PHASE_CODES, read_log

    truth = bench.truth()
    a = read_log(out)
    xyz, datum = truth_on_log(truth, steps, tl["att"], a)
    ref = np.column_stack([a["ref_x"], a["ref_y"], a["ref_z"]])
    err = np.linalg.norm(xyz - ref, axis=1)
    fig = {"datum_m": np.round(datum, 3).tolist()}
    for name in ("takeoff", "settle", "mission", "land", "rotor_loss"):
        m = (a["phase"] == PHASE_CODES[name]) & np.isfinite(err)
        if m.sum() > 10:
            fig[f"rmse_{name}_m"] = round(float(np.sqrt(np.mean(err[m] ** 2))), 3)
            fig[f"rows_{name}"] = int(m.sum())
    qx, qy = truth["qx"], truth["qy"]
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (qx ** 2 + qy ** 2), -1, 1)))
    armed = truth["armed"] > 0
    fig["max_tilt_deg"] = round(float(tilt[armed].max()), 1) if armed.any() else None
    fig["max_alt_m"] = round(float((-truth["pD"][armed]).max()), 2) if armed.any() else None
    faulted = np.nonzero(np.max(np.column_stack([truth[f"theta{i}"] for i in range(1, 7)]), axis=1) > 0.01)[0]
    if faulted.size:
        k0 = faulted[0]
        tw = truth_on_wall(truth, steps)
        w = a["t_boot_ms"] / 1000.0 + px4_wall_offset(tl["att"])
        post = (w >= tw[k0]) & np.isin(a["phase"], [PHASE_CODES["mission"], PHASE_CODES["rotor_loss"]])
        pre = (w < tw[k0]) & (a["phase"] == PHASE_CODES["mission"])
        fig["fault_at_alt_m"] = round(float(-truth["pD"][k0]), 2)
        fig["max_tilt_after_fault_deg"] = round(float(tilt[k0:].max()), 1)
        for nm, m in (("rmse_mission_before_fault_m", pre), ("rmse_after_fault_m", post)):
            m = m & np.isfinite(err)
            if m.sum() > 10:
                fig[nm] = round(float(np.sqrt(np.mean(err[m] ** 2))), 3)
    fig["landed_disarmed"] = bool(truth["armed"][-1] == 0 and -truth["pD"][-1] < 0.1)
    # roll/pitch oscillation: the dominant frequency of the truth's roll while armed and up
    up = armed & (-truth["pD"] > 0.3)
    if up.sum() > 500:
        qw, qz = truth["qw"], truth["qz"]
        roll = np.arctan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx ** 2 + qy ** 2))[up]
        r = roll - roll.mean()
        f = np.fft.rfftfreq(len(r), STEP_S)
        spec = np.abs(np.fft.rfft(r * np.hanning(len(r))))
        band = (f > 0.3) & (f < 10)
        fig["roll_peak_hz"] = round(float(f[band][np.argmax(spec[band])]), 2)
        fig["roll_std_deg"] = round(float(np.degrees(np.std(r))), 2)
    return fig
