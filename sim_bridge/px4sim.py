"""``sim-bridge --px4-sim``: the rotor-level plant as PX4's simulator (SITL or HITL).

PX4 built for an external simulator (``simulator_mavlink``; SITL ``run.sh hexa``, airframe 6011
Hexa X, or a real flight controller in HITL over USB/serial) flies :class:`RotorPlant` with its own
estimator (EKF2) and controllers. The protocol, as the firmware's ``SimulatorMavlink`` speaks it:

- SITL: PX4 is the TCP *client*; we listen on 4560 + instance and take its one connection.
  HITL: the same messages over the flight controller's serial port (pymavlink's mavutil).
- We send HIL_SENSOR every step (accelerometer specific force and gyro FRD; magnetometer and
  barometer at their own rates; ``fields_updated`` says which), HIL_GPS at ``gps_hz`` and
  HIL_STATE_QUATERNION (ground truth, PX4 only logs it) at ``state_hz``.
- PX4 answers with HIL_ACTUATOR_CONTROLS: ``controls[0..5]`` in 0..1 are the motor commands
  (zero while disarmed), ``mode`` & 128 the armed flag, ``flags`` & 1 lockstep.
- Lockstep (PX4 SITL's default build): PX4's clock *is* HIL_SENSOR.time_usec. We step the plant by
  ``dt``, send the sensors of the new state, and wait for PX4's answer before the next step, so
  the flight is the same however loaded the host is. Until PX4's first HIL_ACTUATOR_CONTROLS
  (its controllers start a few seconds into the boot) the steps follow the wall clock. If an
  answer does not come within ``answer_timeout_s`` the step goes on with the last command and
  the miss is counted (a lost packet must not stall the simulation for ever).
- Real time (PX4 built without lockstep, e.g. v1.13.3 ``bin-nolockstep``, and HITL): the plant
  steps on the wall clock and the newest command is held.

Motor order: PX4's output i drives our rotor ``motor_map[i]``; the default is the identity, right
for the project's Hexa X files (PX4's Hexa X order: 1 right, 2 left, 3 front-left, 4 rear-right,
5 front-right, 6 rear-left; checked against the firmware's CA_ROTOR* parameters in
docs/sim_bridge.md). The command goes through the vehicle's ESC map (``esc.thrust_model_factor``;
set PX4's THR_MDL_FAC to the same value so PX4's thrust model matches the plant's).

Magnetometer: the field of the home location's World Magnetic Model, as PX4's own tables give it
(EKF2 and the pre-flight checks compare the measured inclination and strength with them):
declination, inclination and strength are settings, with the defaults for the default home
(PX4 SITL's usual Zurich home), read back from the running firmware (docs/sim_bridge.md).

Faults: the scenario's ``actuator_faults`` (per-motor theta, the plant's ``fault_kind``), with their
times counted from PX4's arming (PX4 takes a while to boot, so a time from the start would not say
when in the flight a fault comes); every arming starts the schedule again from healthy motors, so
each flight on one PX4 sees the same faults.
"""
from __future__ import annotations

import csv
import logging
import math
import socket
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.base.config import load
from sim_bridge.plant import RotorPlant

log = logging.getLogger("sim_bridge.px4sim")

# HIL_SENSOR fields_updated bits (MAVLink HIL_SENSOR_UPDATED_FLAGS, as PX4's SensorSource reads them)
_M = mavlink
ACCEL = _M.HIL_SENSOR_UPDATED_XACC | _M.HIL_SENSOR_UPDATED_YACC | _M.HIL_SENSOR_UPDATED_ZACC
GYRO = _M.HIL_SENSOR_UPDATED_XGYRO | _M.HIL_SENSOR_UPDATED_YGYRO | _M.HIL_SENSOR_UPDATED_ZGYRO
MAG = _M.HIL_SENSOR_UPDATED_XMAG | _M.HIL_SENSOR_UPDATED_YMAG | _M.HIL_SENSOR_UPDATED_ZMAG
BARO = _M.HIL_SENSOR_UPDATED_ABS_PRESSURE | _M.HIL_SENSOR_UPDATED_PRESSURE_ALT | _M.HIL_SENSOR_UPDATED_TEMPERATURE
ARMED_FLAG = mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # HIL_ACTUATOR_CONTROLS.mode
LOCKSTEP_FLAG = 1
R_EARTH = 6378137.0


class PX4SimError(RuntimeError):
    """The PX4 side failed (never connected, closed the link): the message says what and where."""


@dataclass
class HilSettings:
    """The HIL bench: home, magnetic field, sensor rates and the noise the plant's sensor block
    does not model (magnetometer, barometer). Units in the names."""

    home_lat_deg: float = 47.397742      # PX4 SITL's default home (Zurich)
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    # World Magnetic Model at the home, as PX4 v1.15.4's tables give it (read back from the running
    # firmware's estimator_status: mag_inclination_ref_deg, mag_strength_ref_gs, and the EKF2
    # declination): docs/sim_bridge.md
    mag_declination_deg: float = 3.3
    mag_inclination_deg: float = 63.15
    mag_strength_gauss: float = 0.482
    dt_s: float = 0.004                  # 250 Hz IMU, as PX4's Gazebo models
    mag_hz: float = 100.0
    baro_hz: float = 50.0
    gps_hz: float = 10.0
    state_hz: float = 50.0
    mag_noise_gauss: float = 0.001
    baro_noise_m: float = 0.05
    gps_eph_m: float = 0.3               # reported accuracy (HIL_GPS eph/epv, cm)
    gps_epv_m: float = 0.4
    satellites: int = 12
    motor_map: tuple[int, ...] = ()      # PX4 output i -> plant rotor motor_map[i]; () = identity
    lockstep: bool = True
    speed: float = 1.0                   # lockstep: times real time (0: as fast as PX4 answers)
    fast_boot_s: float = 0.0             # lockstep: as fast as PX4 answers until this plant time or the
                                         # first arming (start a real-time companion after it)
    answer_timeout_s: float = 1.0        # lockstep: wall time to wait for PX4's answer to a step
    connect_timeout_s: float = 120.0
    seed: int = 0
    faults: list = field(default_factory=list)  # [(t_s after first arming, theta vector)]


class _TcpServer:
    """Listen on HOST:PORT, accept PX4's one connection; bytes in and out."""

    def __init__(self, host: str, port: int, timeout_s: float):
        self.where = f"tcp {host}:{port}"
        self.srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.srv.bind((host, port))
        except OSError as err:
            self.srv.close()
            raise PX4SimError(f"cannot listen on {self.where}: {err} (another simulator or PX4 instance?)") from None
        self.srv.listen(1)
        self.timeout_s = timeout_s
        self.sock: socket.socket | None = None

    def accept(self, running=lambda: True) -> str | None:
        """PX4's connection (its address), or None when ``running()`` turned false while waiting."""
        t_end = time.monotonic() + self.timeout_s
        self.srv.settimeout(0.2)
        while True:
            try:
                self.sock, peer = self.srv.accept()
                break
            except socket.timeout:
                if not running():
                    return None
                if time.monotonic() > t_end:
                    raise PX4SimError(f"PX4 did not connect to {self.where} within {self.timeout_s:g} s "
                                      "(is PX4 started for an external simulator, with this instance's port?)") from None
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return f"{peer[0]}:{peer[1]}"

    def write(self, data: bytes) -> None:
        try:
            self.sock.sendall(data)
        except OSError as err:
            raise PX4SimError(f"PX4 link {self.where} dropped while sending: {err}") from None

    def read(self, timeout_s: float) -> bytes:
        self.sock.settimeout(max(timeout_s, 0.0) or 1e-6)
        try:
            data = self.sock.recv(65536)
        except (socket.timeout, BlockingIOError):
            return b""
        except OSError as err:
            raise PX4SimError(f"PX4 link {self.where} dropped: {err}") from None
        if not data:
            raise PX4SimError(f"PX4 closed the simulator link {self.where}")
        return data

    def close(self) -> None:
        for s in (self.sock, self.srv):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass


class _Serial:
    """A serial device (HITL: the flight controller's USB or TELEM port) through mavutil."""

    def __init__(self, device: str, baud: int):
        from pymavlink import mavutil

        self.where = f"serial {device} at {baud} baud"
        try:
            self.port = mavutil.mavserial(device, baud=baud, autoreconnect=False)
        except Exception as err:  # serial raises its own exception types
            raise PX4SimError(f"cannot open {self.where}: {err}") from None

    def accept(self, running=lambda: True) -> str:
        return self.where

    def write(self, data: bytes) -> None:
        try:
            self.port.write(data)
        except Exception as err:
            raise PX4SimError(f"{self.where}: write failed: {err}") from None

    def read(self, timeout_s: float) -> bytes:
        t_end = time.monotonic() + max(timeout_s, 0.0)
        while True:
            try:
                data = self.port.recv(4096)
            except Exception as err:
                raise PX4SimError(f"{self.where}: read failed: {err}") from None
            if data:
                return bytes(data)
            if time.monotonic() >= t_end:
                return b""
            time.sleep(0.0005)

    def close(self) -> None:
        try:
            self.port.close()
        except Exception:
            pass


def open_transport(url: str, instance: int, timeout_s: float):
    """``tcpin:HOST:PORT`` (default: tcpin:127.0.0.1:4560+instance) or ``/dev/DEVICE[,BAUD]``."""
    if not url:
        url = f"tcpin:127.0.0.1:{4560 + instance}"
    if url.startswith("tcpin:"):
        host, _, port = url[len("tcpin:"):].rpartition(":")
        try:
            p = int(port)
        except ValueError:
            raise PX4SimError(f"--px4-link {url!r}: the port {port!r} is not a number") from None
        return _TcpServer(host or "127.0.0.1", p, timeout_s)
    if url.startswith("/dev/") or url.startswith("COM"):
        dev, _, baud = url.partition(",")
        try:
            b = int(baud) if baud else 921600
        except ValueError:
            raise PX4SimError(f"--px4-link {url!r}: the baud rate {baud!r} is not a number") from None
        return _Serial(dev, b)
    raise PX4SimError(f"--px4-link {url!r}: expected tcpin:HOST:PORT (PX4 SITL connects to it) or a serial "
                      "device /dev/...,BAUD (HITL)")


def mag_field_ned(s: HilSettings) -> np.ndarray:
    d, i = math.radians(s.mag_declination_deg), math.radians(s.mag_inclination_deg)
    return s.mag_strength_gauss * np.array([math.cos(i) * math.cos(d), math.cos(i) * math.sin(d), math.sin(i)])


def quat_to_dcm(q) -> np.ndarray:
    """Body FRD -> NED rotation of quaternion [w x y z]."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def pressure_hpa(alt_m: float) -> float:
    """ISA troposphere: static pressure at a geometric altitude (as PX4's own simulators)."""
    return 1013.25 * (1.0 - 2.25577e-5 * alt_m) ** 5.25588


class PX4Sim:
    """The plant under PX4: ``run()`` until PX4 leaves, ``stop()`` from a signal handler."""

    def __init__(self, plant: RotorPlant, settings: HilSettings, transport, ground_truth_path=None,
                 timing_path=None):
        self.plant, self.s, self.io = plant, settings, transport
        n = plant.n
        self.map = np.array(settings.motor_map or range(n), int)
        if sorted(self.map.tolist()) != list(range(n)):
            raise ValueError(f"motor_map must be a permutation of 0..{n - 1}, got {list(settings.motor_map)}")
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=51)  # any ids: PX4 reads the messages only
        self.mav.robust_parsing = True
        self.rng = np.random.default_rng(np.random.SeedSequence([settings.seed, 0x4C1]))
        self.m_ned = mag_field_ned(settings)
        self.cmd = np.zeros(n)
        self.armed = False
        self.t_armed: float | None = None
        self.arm_count = 0
        self.faults = sorted(settings.faults, key=lambda f: f[0])
        self._fault_k = 0
        self.t_us = 0
        self.running = True
        self.stats = {"steps": 0, "sensor_sent": 0, "gps_sent": 0, "controls_in": 0, "bad_data": 0,
                      "controls_rejected": 0, "answer_timeouts": 0, "other_in": 0, "lockstep_px4": None}
        self._gt = None
        if ground_truth_path:
            self._gt_file = open(ground_truth_path, "w", newline="")
            self._gt = csv.writer(self._gt_file)
            self._gt.writerow(["t_s", "time_usec", "pN", "pE", "pD", "vN", "vE", "vD", "qw", "qx", "qy", "qz",
                               "p", "q", "r"] + [f"c{i + 1}" for i in range(n)] + [f"theta{i + 1}" for i in range(n)]
                              + ["armed"])
        # the latency bench's wall-clock record (docs/px4.md): the wall time of each plant step and
        # of each HIL_ACTUATOR_CONTROLS received, with its controls as received (before the motor map)
        self._tm = None
        if timing_path:
            self._tm_file = open(timing_path, "w", newline="")
            self._tm = csv.writer(self._tm_file)
            self._tm.writerow(["kind", "wall_s", "t_s"] + [f"c{i + 1}" for i in range(n)])
        self._theta = np.zeros(n)
        self._every = {k: max(1, round(1.0 / (hz * settings.dt_s))) for k, hz in
                       (("mag", settings.mag_hz), ("baro", settings.baro_hz), ("gps", settings.gps_hz),
                        ("state", settings.state_hz))}

    # ------------------------------------------------------------------ messages in
    def _handle(self, data: bytes) -> int:
        """Parse bytes from PX4; return how many HIL_ACTUATOR_CONTROLS they held."""
        n_ctrl = 0
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception as err:  # pymavlink raises on some malformed frames even when robust
            self.stats["bad_data"] += 1
            log.warning("malformed data from PX4 on %s skipped: %s", self.io.where, err)
            return 0
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA":
                self.stats["bad_data"] += 1
                continue
            if t != "HIL_ACTUATOR_CONTROLS":
                self.stats["other_in"] += 1
                continue
            c = np.asarray(m.controls[:self.plant.n], float)
            if self._tm is not None:
                self._tm.writerow(["rx", f"{time.time():.6f}", f"{self.plant.t:.4f}", *[f"{v:.5f}" for v in c]])
            if not np.all(np.isfinite(c)):
                self.stats["controls_rejected"] += 1
                log.warning("HIL_ACTUATOR_CONTROLS with non-finite motor values ignored: %s", list(c))
                continue
            if np.any(c < -1e-3) or np.any(c > 1.0 + 1e-3):
                self.stats["controls_rejected"] += 1
                log.warning("HIL_ACTUATOR_CONTROLS outside 0..1 clipped: %s", np.round(c, 4).tolist())
            self.stats["controls_in"] += 1
            self.stats["lockstep_px4"] = bool(m.flags & LOCKSTEP_FLAG)
            armed = bool(m.mode & ARMED_FLAG)
            if armed and not self.armed:
                log.info("PX4 armed at t=%.3f s", self.plant.t)
                self._new_flight()
            elif self.armed and not armed:
                log.info("PX4 disarmed at t=%.3f s", self.plant.t)
            self.armed = armed
            cmd = np.zeros(self.plant.n)
            if armed:
                cmd[self.map] = np.clip(c, 0.0, 1.0)
            self.cmd = cmd
            n_ctrl += 1
        return n_ctrl

    # ------------------------------------------------------------------ messages out
    def _send(self, msg) -> None:
        self.io.write(msg.pack(self.mav))

    def _sensors(self, k: int) -> None:
        p, s = self.plant, self.s
        y = p.sense()
        acc, gyr = y["accel"], y["gyro"]
        fields = ACCEL | GYRO
        q = p.quaternion
        mag = np.zeros(3)
        if k % self._every["mag"] == 0:
            mag = quat_to_dcm(q).T @ self.m_ned + s.mag_noise_gauss * self.rng.standard_normal(3)
            fields |= MAG
        alt = s.home_alt_m - p.position_ned[2]
        baro_alt = alt + s.baro_noise_m * self.rng.standard_normal()
        if k % self._every["baro"] == 0:
            fields |= BARO
        self._send(self.mav.hil_sensor_encode(
            self.t_us, float(acc[0]), float(acc[1]), float(acc[2]), float(gyr[0]), float(gyr[1]), float(gyr[2]),
            float(mag[0]), float(mag[1]), float(mag[2]), pressure_hpa(baro_alt), 0.0, float(baro_alt),
            15.0 - 0.0065 * alt, fields, 0))
        self.stats["sensor_sent"] += 1
        if k % self._every["gps"] == 0:
            pos, vel = y["position"], y["velocity"]
            lat, lon, a = self._geodetic(pos)
            v_h = math.hypot(vel[0], vel[1])
            cog = int(round(math.degrees(math.atan2(vel[1], vel[0])) % 360.0 * 100)) % 36000 if v_h > 0.2 else 65535
            self._send(self.mav.hil_gps_encode(
                self.t_us, mavlink.GPS_FIX_TYPE_3D_FIX, lat, lon, a, int(s.gps_eph_m * 100), int(s.gps_epv_m * 100),
                _u16(v_h * 100), _i16(vel[0] * 100), _i16(vel[1] * 100), _i16(vel[2] * 100), cog, s.satellites, 0, 0))
            self.stats["gps_sent"] += 1
        if k % self._every["state"] == 0:
            pos, vel, w = p.position_ned, p.velocity_ned, p.rates_frd
            lat, lon, a = self._geodetic(pos)
            sf = p.specific_force_frd * (1000.0 / 9.80665)
            self._send(self.mav.hil_state_quaternion_encode(
                self.t_us, [float(v) for v in q], float(w[0]), float(w[1]), float(w[2]), lat, lon, a,
                _i16(vel[0] * 100), _i16(vel[1] * 100), _i16(vel[2] * 100), 0, 0,
                _i16(sf[0]), _i16(sf[1]), _i16(sf[2])))

    def _geodetic(self, pos):
        s = self.s
        lat = s.home_lat_deg + math.degrees(pos[0] / R_EARTH)
        lon = s.home_lon_deg + math.degrees(pos[1] / (R_EARTH * math.cos(math.radians(s.home_lat_deg))))
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((s.home_alt_m - pos[2]) * 1000))

    # ------------------------------------------------------------------ loop
    def _new_flight(self) -> None:
        """An arming: the fault schedule starts again from healthy motors (one schedule per flight)."""
        self.t_armed = self.plant.t
        self.arm_count += 1
        self._fault_k = 0
        if np.any(self._theta):
            self._theta = np.zeros(self.plant.n)
            self.plant.set_fault(self._theta)

    def _faults_now(self) -> None:
        if self.t_armed is None:
            return
        while self._fault_k < len(self.faults) and self.plant.t - self.t_armed >= self.faults[self._fault_k][0]:
            t_rel, theta = self.faults[self._fault_k]
            self._theta = np.asarray(theta, float)
            self.plant.set_fault(self._theta)
            log.warning("fault at t=%.3f s (%.2f s after arming): theta %s", self.plant.t, t_rel,
                        np.round(self._theta, 3).tolist())
            self._fault_k += 1

    def _write_truth(self) -> None:
        p = self.plant
        self._gt.writerow([f"{p.t:.4f}", self.t_us, *[f"{v:.5f}" for v in p.s[0:13]],
                           *[f"{v:.4f}" for v in self.cmd], *[f"{v:.3f}" for v in self._theta], int(self.armed)])

    def step(self, k: int) -> None:
        self._faults_now()
        self.plant.step(self.cmd, self.s.dt_s)
        self.t_us = int(round(self.plant.t * 1e6))
        self.stats["steps"] += 1
        if self._gt is not None:
            self._write_truth()
        if self._tm is not None:
            self._tm.writerow(["step", f"{time.time():.6f}", f"{self.plant.t:.4f}"])
        self._sensors(k)

    def run(self, duration_s: float | None = None) -> None:
        peer = self.io.accept(lambda: self.running)
        if peer is None:
            return
        log.info("PX4 connected from %s on %s", peer, self.io.where)
        print(f"sim-bridge --px4-sim: PX4 connected ({peer} on {self.io.where})", flush=True)
        dt = self.s.dt_s
        t0 = time.monotonic()
        k = 0
        got_first = False
        wall_next = time.monotonic()
        was_paced = True
        while self.running and (duration_s is None or time.monotonic() - t0 < duration_s):
            k += 1
            self.step(k)
            lockstepped = self.s.lockstep and got_first
            if lockstepped:
                self._await_answer(k)
            # wall-clock pacing: real time before PX4's controllers start and without lockstep; in
            # lockstep `speed` times real time once the plant is past `fast_boot_s` (0: as fast as PX4 goes)
            paced = not lockstepped or (self.s.speed > 0 and (self.plant.t >= self.s.fast_boot_s or
                                                              self.t_armed is not None))
            if not paced:
                was_paced = False
                continue
            if not was_paced:
                wall_next = time.monotonic()
                was_paced = True
            wall_next += dt / (self.s.speed if lockstepped else 1.0)
            while self.running:
                left = wall_next - time.monotonic()
                if left <= 0:
                    break
                if self._handle(self.io.read(left)):
                    got_first = True
            if wall_next < time.monotonic() - 0.5:  # fell behind (a busy host): do not race to catch up
                wall_next = time.monotonic()
            got_first = got_first or self.stats["controls_in"] > 0

    def _await_answer(self, k: int) -> None:
        """Lockstep: read until PX4's HIL_ACTUATOR_CONTROLS for this step (or the timeout)."""
        t_end = time.monotonic() + self.s.answer_timeout_s
        while self.running:
            left = t_end - time.monotonic()
            if left <= 0:
                self.stats["answer_timeouts"] += 1
                n = self.stats["answer_timeouts"]
                if n in (1, 10, 100) or n % 1000 == 0:
                    log.warning("PX4 did not answer step %d (t=%.3f s) within %.1f s (%d so far); going on with "
                                "the last command", k, self.plant.t, self.s.answer_timeout_s, n)
                return
            if self._handle(self.io.read(left)):
                return

    def stop(self) -> None:
        self.running = False

    def close(self) -> None:
        self.io.close()
        if self._gt is not None:
            self._gt_file.close()
            self._gt = None
        if self._tm is not None:
            self._tm_file.close()
            self._tm = None


def _i16(v: float) -> int:
    return int(max(-32768, min(32767, round(v))))


def _u16(v: float) -> int:
    return int(max(0, min(65535, round(v))))


def _floats(text: str, n: int, what: str) -> list[float]:
    parts = text.split(",")
    try:
        vals = [float(x) for x in parts]
    except ValueError:
        vals = []
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise PX4SimError(f"{what} {text!r}: expected {n} comma-separated numbers")
    return vals


def settings_from_args(args, n_motors: int) -> HilSettings:
    

    kw: dict = {"lockstep": not args.px4_realtime, "seed": args.seed or 0,
                "connect_timeout_s": getattr(args, "px4_connect_timeout", 120.0)}
    if args.home:
        kw["home_lat_deg"], kw["home_lon_deg"], kw["home_alt_m"] = _floats(args.home, 3, "--home")
    if args.mag:
        kw["mag_declination_deg"], kw["mag_inclination_deg"], kw["mag_strength_gauss"] = _floats(args.mag, 3, "--mag")
        if not 0.05 <= kw["mag_strength_gauss"] <= 1.0:
            raise PX4SimError(f"--mag: strength {kw['mag_strength_gauss']} gauss is not an Earth field (0.25-0.65)")
    if args.dt:
        kw["dt_s"] = args.dt
    if args.speed is not None:
        if not (args.speed >= 0 and math.isfinite(args.speed)):
            raise PX4SimError(f"--speed {args.speed}: expected a number >= 0 (0: as fast as PX4 answers)")
        kw["speed"] = args.speed
    if args.fast_boot is not None:
        kw["fast_boot_s"] = max(0.0, args.fast_boot)
    if args.motor_map:
        m = [int(v) - 1 for v in _floats(args.motor_map, n_motors, "--motor-map")]
        if sorted(m) != list(range(n_motors)):
            raise PX4SimError(f"--motor-map {args.motor_map!r}: must name each of the {n_motors} rotors once (1-based)")
        kw["motor_map"] = tuple(m)
    if args.scenario:
        sc = load("scenario", args.scenario)
        kw["faults"] = [(f.t_s, list(f.theta)) for f in sc.actuator_faults]
        for _, th in kw["faults"]:
            if len(th) != n_motors:
                raise PX4SimError(f"--scenario {args.scenario}: a fault theta has {len(th)} values, the plant has "
                                  f"{n_motors} rotors")
        if args.seed is None:
            kw["seed"] = sc.seed
    return HilSettings(**kw)


def with_wind(setup, text: str):
    """The preset with its wind replaced: ``calm`` (none at all) or a mean ``N,E,D`` [m/s] (gusts and
    turbulence kept)."""
    import dataclasses

    from companion.base.config import validate
    from sim_bridge.plant.config import WindConfig

    if text.strip().lower() == "calm":
        wind = WindConfig()
    else:
        mean = _floats(text, 3, "--wind")
        data = {**setup.preset.wind.model_dump(), "mean_ned_mps": mean}
        try:
            wind = validate(WindConfig, data, "--wind")
        except ValueError as err:
            raise PX4SimError(str(err)) from None
    return dataclasses.replace(setup, preset=setup.preset.model_copy(update={"wind": wind}))


def main(args) -> int:
    """``sim-bridge --px4-sim``: exit 0 when stopped or PX4 left cleanly at the end, 2 on bad options,
    3 when PX4 never connected or the link dropped (the message says which)."""
    import signal
    import sys

    from companion.base.config import ConfigError
    

    try:
        setup = load("plant", args.plant)
        if args.wind:
            setup = with_wind(setup, args.wind)
        plant = RotorPlant(setup, seed=args.seed or 0)
        settings = settings_from_args(args, plant.n)
    except (ConfigError, ValueError, PX4SimError, OSError) as err:
        print(f"sim-bridge --px4-sim: {err}", file=sys.stderr)
        return 2
    try:
        io = open_transport(args.px4_link, args.instance, settings.connect_timeout_s)
    except PX4SimError as err:
        print(f"sim-bridge --px4-sim: {err}", file=sys.stderr)
        return 3
    sim = PX4Sim(plant, settings, io, ground_truth_path=args.ground_truth,
                 timing_path=getattr(args, "px4_timing_log", None))
    signal.signal(signal.SIGTERM, lambda *_: sim.stop())
    print(f"sim-bridge --px4-sim: plant {setup.preset.name} ({setup.vehicle.name}, {plant.n} rotors), "
          f"{'lockstep' if settings.lockstep else 'real time'}, dt {settings.dt_s} s, waiting for PX4 on "
          f"{io.where}", flush=True)
    rc = 0
    try:
        sim.run(args.duration)
    except PX4SimError as err:
        print(f"sim-bridge --px4-sim: {err} (at plant time {plant.t:.2f} s, {sim.stats['steps']} steps)",
              file=sys.stderr, flush=True)
        rc = 3
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
        print("sim-bridge --px4-sim: " + ", ".join(f"{k} {v}" for k, v in sim.stats.items()), flush=True)
        if args.stats_json:
            import json

            with open(args.stats_json, "w") as fh:
                json.dump({**sim.stats, "t_s": plant.t, "t_armed_s": sim.t_armed}, fh, indent=1)
    return rc
