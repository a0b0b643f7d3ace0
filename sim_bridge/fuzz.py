"""MAVLink fuzzing: a seeded frame generator and a harness that checks a UDP target survives it.

Generator (:class:`FuzzGenerator`, pure, seeded; ``frames(n)`` yields ``(kind, datagram)``):

==============  ==========================================================================
random_bytes    1..300 random bytes, half of them starting with a MAVLink magic byte
truncated       a valid frame cut short
bitflip         a valid frame with 1..4 flipped bits (CRC left as is)
bad_crc         a valid frame with a wrong checksum
extreme         a *valid* frame (right CRC) with NaN / inf / +-3.4e38 / out-of-range values in
                fields the receiver must check: setpoints and commands for an autopilot
                (``profile="to_autopilot"``), telemetry for a companion (``"to_companion"``);
                every autopilot-profile frame of this kind must be rejected by a correct receiver
unknown_id      well-formed MAVLink 2 framing with a message id the dialect does not have
multi           2..6 frames of the kinds above in one datagram (resynchronisation)
v1              MAVLink 1 frames (extreme or benign)
benign          valid frames of random other message types with random field values (never
                commands, setpoints or PARAM_SET: nothing a correct receiver would act on)
flood           a burst of 20..200 benign frames back to back (sent at ``flood_factor`` x the rate)
==============  ==========================================================================

Frames carry the identity of the peer they impersonate (default the companion, 255/190, so they
reach the deepest handlers of the simulator; ``to_companion`` impersonates the autopilot, 1/1).

Harness: :class:`FuzzSender` paces datagrams to ``(host, port)`` (floods unpaced), bounded in count
and wall time. :func:`run_sim_campaign` starts the simulator as a process (real time), flies it with
a :class:`~sim_bridge.pilot.HoverPilot` to a 2 m hover, injects the fuzz stream into the
simulator's port from another socket, and reports frames sent, crashes (the process died),
hangs (heartbeat gap > 2.5 s or no ATTITUDE for 1 s), whether the flight continued (armed,
OFFBOARD, no failsafe, within 1 m of the hover point at the end), the telemetry rate the pilot saw
(loop rate), and the simulator's counters (``nan_setpoints_seen`` = ``nonfinite_setpoints``).
"""
from __future__ import annotations

import json
import math
import os
import random
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from companion.base.net import free_udp_port
from sim_bridge.simulator import HANDLED_COMMANDS, PARAMS_READ

F32_MAX = 3.4028234e38
BAD_FLOATS = (math.nan, math.inf, -math.inf, F32_MAX, -F32_MAX, 1e30, -1e30)
ODD_FLOATS = BAD_FLOATS + (0.0, -0.0, 1e-45, -1e-45, 1.0, -1.0)
INT_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
              "int32_t": (-2 ** 31, 2 ** 31 - 1), "uint32_t": (0, 2 ** 32 - 1), "int64_t": (-2 ** 63, 2 ** 63 - 1),
              "uint64_t": (0, 2 ** 64 - 1), "uint8_t_mavlink_version": (0, 255)}
KINDS = ("random_bytes", "truncated", "bitflip", "bad_crc", "extreme", "unknown_id", "multi", "v1",
         "benign", "flood")
DEFAULT_WEIGHTS = {"random_bytes": 0.14, "truncated": 0.12, "bitflip": 0.14, "bad_crc": 0.10, "extreme": 0.22,
                   "unknown_id": 0.08, "multi": 0.05, "v1": 0.05, "benign": 0.06, "flood": 0.002}
# never generated as "benign": a receiver may legitimately act on them
ACTIONABLE = {"COMMAND_LONG", "COMMAND_INT", "SET_ACTUATOR_CONTROL_TARGET", "SET_ATTITUDE_TARGET", "PARAM_SET",
              "PARAM_EXT_SET", "SETUP_SIGNING", "SET_MODE", "SET_POSITION_TARGET_LOCAL_NED",
              "SET_POSITION_TARGET_GLOBAL_INT", "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE", "MISSION_ITEM",
              "MISSION_ITEM_INT", "MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
              "FILE_TRANSFER_PROTOCOL", "SET_GPS_GLOBAL_ORIGIN", "SET_HOME_POSITION", "PARAM_REQUEST_LIST"}
TELEMETRY = ("ATTITUDE", "LOCAL_POSITION_NED", "ODOMETRY", "HIGHRES_IMU", "ATTITUDE_QUATERNION",
             "GLOBAL_POSITION_INT", "HEARTBEAT", "COMMAND_ACK", "SYS_STATUS", "EXTENDED_SYS_STATE",
             "TIMESYNC", "ALTITUDE", "BATTERY_STATUS", "HOME_POSITION", "PARAM_VALUE")
PARAM_NAMES = (b"COM_OF_LOSS_T", b"COM_OBL_RC_ACT", b"MPC_LAND_SPEED", b"SYS_FAILURE_EN", b"MC_RATE_K",
               b"THR_MDL_FAC", b"NOPE_NOT_A_PARAM")


class _Sink:
    def write(self, b):  # pragma: no cover - frames are packed, not sent, by the generator
        pass


class FuzzGenerator:
    """Seeded MAVLink fuzz frames (see the module docstring)."""

    def __init__(self, seed: int = 0, profile: str = "to_autopilot", sysid: int | None = None,
                 compid: int | None = None, target: tuple[int, int] | None = None,
                 weights: dict[str, float] | None = None):
        if profile not in ("to_autopilot", "to_companion"):
            raise ValueError(f"profile must be to_autopilot or to_companion, got {profile!r}")
        self.profile = profile
        self.rng = random.Random(seed)
        own = (255, 190) if profile == "to_autopilot" else (1, 1)
        self.sysid = own[0] if sysid is None else sysid
        self.compid = own[1] if compid is None else compid
        self.target = target or ((1, 1) if profile == "to_autopilot" else (255, 190))
        self.mav = mavlink.MAVLink(_Sink(), srcSystem=self.sysid, srcComponent=self.compid)
        w = dict(DEFAULT_WEIGHTS, **(weights or {}))
        unknown = set(w) - set(KINDS)
        if unknown:
            raise ValueError(f"unknown fuzz kinds {sorted(unknown)}")
        self.kinds = [k for k in KINDS if w.get(k, 0) > 0]
        self.cum = []
        acc = 0.0
        for k in self.kinds:
            acc += w[k]
            self.cum.append(acc)
        self.benign_types = sorted(n for n, c in ((c.msgname, c) for c in mavlink.mavlink_map.values())
                                   if n not in ACTIONABLE)
        self.classes = {c.msgname: c for c in mavlink.mavlink_map.values()}
        self.counts: Counter = Counter()  # datagrams per kind
        self.nonfinite_setpoints = 0  # intact setpoint frames with a NaN/inf field (kinds extreme, v1)
        self._last_nonfinite = False

    # ------------------------------------------------------------------ primitives
    def _pick_kind(self) -> str:
        x = self.rng.random() * self.cum[-1]
        for k, c in zip(self.kinds, self.cum):
            if x < c:
                return k
        return self.kinds[-1]

    def _pack(self, msg, v1: bool = False) -> bytes:
        self.mav.seq = self.rng.randrange(256)
        return bytes(msg.pack(self.mav, force_mavlink1=v1))

    def _value(self, ftype: str, extreme: bool):
        r = self.rng
        if ftype in ("float", "double"):
            if extreme and r.random() < 0.6:
                return r.choice(ODD_FLOATS)
            return r.uniform(-1e3, 1e3) if r.random() < 0.5 else r.uniform(-2, 2)
        if ftype == "char":
            return r.randrange(256)
        lo, hi = INT_RANGES.get(ftype, (0, 255))
        if extreme and r.random() < 0.6:
            return r.choice((lo, hi, 0))
        return r.randint(lo, hi)

    def _random_msg(self, name: str, extreme: bool = False):
        cls = self.classes[name]
        args = []
        for fname, ftype, n in zip(cls.fieldnames, cls.fieldtypes, cls.array_lengths):
            if ftype == "char":
                ln = n or 1
                if name in ("PARAM_REQUEST_READ", "PARAM_VALUE") and fname == "param_id" and self.rng.random() < 0.7:
                    args.append(self.rng.choice(PARAM_NAMES))
                else:
                    args.append(bytes(self.rng.randrange(32, 127) for _ in range(self.rng.randint(0, ln))))
            elif n:
                args.append([self._value(ftype, extreme) for _ in range(n)])
            else:
                args.append(self._value(ftype, extreme))
        return cls(*args)

    def _bad(self, valid: tuple[float, ...] = BAD_FLOATS):
        return self.rng.choice(valid)

    # ------------------------------------------------------------------ message makers
    def valid_frame(self, v1: bool = False) -> bytes:
        """A valid, harmless frame of a random type (what the bit flips start from)."""
        return self._benign(v1)

    def _benign(self, v1: bool = False) -> bytes:
        for _ in range(20):
            name = self.rng.choice(self.benign_types)
            cls = self.classes[name]
            if v1 and cls.id > 255:
                continue
            try:
                return self._pack(self._random_msg(name), v1)
            except (struct.error, OverflowError, ValueError, TypeError):
                continue
        return self._pack(self.mav.heartbeat_encode(6, 8, 0, 0, 0), v1)

    def _extreme_autopilot(self, v1: bool = False) -> bytes:
        r, ts, tc = self.rng, *self.target
        if r.random() < 0.1:
            ts, tc = 0, 0  # broadcast
        k = r.random()
        if k < 0.35:  # SET_ACTUATOR_CONTROL_TARGET, >= 1 of controls 0..5 invalid
            c = [r.random() for _ in range(8)]
            for i in r.sample(range(6), r.randint(1, 6)):
                c[i] = self._bad(BAD_FLOATS + (-1.0, 2.0, 1e6, -1e-3))
            group = 0 if r.random() < 0.8 else r.randrange(256)
            msg = self.mav.set_actuator_control_target_encode(r.randrange(2 ** 63), group, ts, tc, c)
            nonfinite = not all(map(math.isfinite, c))
        elif k < 0.65:  # SET_ATTITUDE_TARGET: invalid thrust, or used rates invalid
            q = [r.uniform(-1, 1) for _ in range(4)]
            rates = [r.uniform(-3, 3) for _ in range(3)]
            if r.random() < 0.5:
                thrust = self._bad(BAD_FLOATS + (-0.1, 1.5, 1e6))
                mask = r.randrange(256)
                if r.random() < 0.5:
                    q[r.randrange(4)] = self._bad()
            else:
                thrust = r.random()
                mask = r.choice((0, mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE))  # rates used (and attitude or not)
                rates[r.randrange(3)] = self._bad(BAD_FLOATS + (25.0, -25.0))
            msg = self.mav.set_attitude_target_encode(r.randrange(2 ** 32), ts, tc, mask, q, *rates, thrust)
            nonfinite = not all(map(math.isfinite, [*q, *rates, thrust]))
        elif k < 0.85:  # COMMAND_LONG / COMMAND_INT with a non-finite parameter it needs
            if r.random() < 0.7:
                cmd = r.choice(list(PARAMS_READ))
                p = [self._value("float", True) for _ in range(7)]
                p[r.randrange(PARAMS_READ[cmd])] = r.choice((math.nan, math.inf, -math.inf))
            else:
                cmd = r.randrange(65536)
                while cmd in HANDLED_COMMANDS:
                    cmd = r.randrange(65536)
                p = [self._value("float", True) for _ in range(7)]
            if r.random() < 0.7:
                msg = self.mav.command_long_encode(ts, tc, cmd, r.randrange(256), *p)
            else:
                msg = self.mav.command_int_encode(ts, tc, r.randrange(256), cmd, r.randrange(256), r.randrange(256),
                                                  *p[:4], r.randint(-2 ** 31, 2 ** 31 - 1),
                                                  r.randint(-2 ** 31, 2 ** 31 - 1), p[6])
            nonfinite = False
        elif k < 0.93:  # PARAM_SET with a non-finite value
            msg = self.mav.param_set_encode(ts, tc, r.choice(PARAM_NAMES), r.choice((math.nan, math.inf, -math.inf)),
                                            r.randrange(1, 11))
            nonfinite = False
        else:  # other handled messages with extreme integers and floats
            msg = self._random_msg(r.choice(("TIMESYNC", "PARAM_REQUEST_READ", "HEARTBEAT", "PING",
                                              "SYSTEM_TIME")), extreme=True)
            nonfinite = False
        try:
            buf = self._pack(msg, v1)
        except (struct.error, OverflowError, ValueError):
            return self._benign(v1)
        self._last_nonfinite = nonfinite
        return buf

    def _extreme_companion(self, v1: bool = False) -> bytes:
        name = self.rng.choice(TELEMETRY)
        for _ in range(10):
            try:
                return self._pack(self._random_msg(name, extreme=True), v1)
            except (struct.error, OverflowError, ValueError, TypeError):
                continue
        return self._benign(v1)

    def extreme(self, v1: bool = False) -> bytes:
        if self.profile == "to_autopilot":
            return self._extreme_autopilot(v1)
        return self._extreme_companion(v1)

    def random_bytes(self) -> bytes:
        r = self.rng
        b = bytearray(r.randbytes(r.randint(1, 300)))
        if r.random() < 0.5:
            b[0] = r.choice((0xFD, 0xFE))
        return bytes(b)

    def truncated(self) -> bytes:
        f = self.extreme() if self.rng.random() < 0.5 else self._benign()
        return f[:self.rng.randint(1, max(1, len(f) - 1))]

    def bitflip(self) -> bytes:
        f = bytearray(self.extreme() if self.rng.random() < 0.5 else self._benign())
        for _ in range(self.rng.randint(1, 4)):
            i = self.rng.randrange(len(f) * 8)
            f[i // 8] ^= 1 << (i % 8)
        return bytes(f)

    def bad_crc(self) -> bytes:
        f = bytearray(self.extreme() if self.rng.random() < 0.5 else self._benign())
        crc_at = len(f) - 2
        f[crc_at] ^= self.rng.randrange(1, 256)
        return bytes(f)

    def unknown_id(self) -> bytes:
        r = self.rng
        known = mavlink.mavlink_map
        mid = r.randrange(1 << 24)
        while mid in known:
            mid = r.randrange(1 << 24)
        payload = r.randbytes(r.randint(1, 255))
        hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, r.randrange(256), self.sysid, self.compid,
                          mid & 0xFFFF, mid >> 16)
        crc = mavlink.x25crc(hdr[1:] + payload)
        crc.accumulate(bytes([r.randrange(256)]))
        return hdr + payload + struct.pack("<H", crc.crc)

    def multi(self) -> bytes:
        parts = []
        for _ in range(self.rng.randint(2, 6)):
            parts.append(self._one(self.rng.choice(("random_bytes", "truncated", "bitflip", "bad_crc", "extreme",
                                                    "unknown_id", "benign")), count=False))
        return b"".join(parts)

    def v1(self) -> bytes:
        return self.extreme(v1=True) if self.rng.random() < 0.6 else self._benign(v1=True)

    def flood(self) -> list[bytes]:
        return [self._benign() for _ in range(self.rng.randint(20, 200))]

    def _counted(self, make) -> bytes:
        """An intact setpoint frame made by ``make``; counts it if it carries a NaN/inf."""
        self._last_nonfinite = False
        buf = make()
        if self._last_nonfinite:
            self.nonfinite_setpoints += 1
        self._last_nonfinite = False
        return buf

    def _one(self, kind: str, count: bool = True) -> bytes:
        if count and kind == "extreme":
            return self._counted(self.extreme)
        if count and kind == "v1":
            return self._counted(self.v1)
        return {"random_bytes": self.random_bytes, "truncated": self.truncated, "bitflip": self.bitflip,
                "bad_crc": self.bad_crc, "extreme": self.extreme, "unknown_id": self.unknown_id,
                "multi": self.multi, "v1": self.v1, "benign": self._benign}[kind]()

    # ------------------------------------------------------------------ stream
    def frames(self, n: int):
        """Yield ``(kind, datagram)`` for ``n`` datagrams (a flood counts each of its frames)."""
        sent = 0
        while sent < n:
            kind = self._pick_kind()
            if kind == "flood":
                for d in self.flood()[: n - sent]:
                    self.counts[kind] += 1
                    sent += 1
                    yield kind, d
                continue
            self.counts[kind] += 1
            sent += 1
            yield kind, self._one(kind)


class FuzzSender:
    """Sends a generator's datagrams to a UDP target at ``rate`` datagrams/s (floods faster)."""

    def __init__(self, target: tuple[str, int], gen: FuzzGenerator, rate: float = 5000.0,
                 flood_factor: float = 5.0):
        self.target = target
        self.gen = gen
        self.rate = float(rate)
        self.flood_factor = float(flood_factor)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sent = 0
        self.bytes = 0
        self.errors = 0

    def run(self, n: int, max_wall_s: float = 3600.0, should_stop=None) -> dict:
        t0 = time.monotonic()
        period = 1.0 / self.rate if self.rate > 0 else 0.0
        next_t = t0
        check = 0
        for kind, d in self.gen.frames(n):
            if period:
                next_t += period if kind != "flood" else period / self.flood_factor
                delay = next_t - time.monotonic()
                if delay > 0.002:
                    time.sleep(delay)
                elif delay < -0.5:
                    next_t = time.monotonic()  # fell behind: do not burst to catch up
            try:
                self.sock.sendto(d, self.target)
                self.sent += 1
                self.bytes += len(d)
            except (BlockingIOError, OSError):
                self.errors += 1  # full buffer or target gone (ECONNREFUSED): counted
            check += 1
            if check >= 2000:
                check = 0
                if time.monotonic() - t0 > max_wall_s or (should_stop is not None and should_stop()):
                    break
        wall = time.monotonic() - t0
        return {"datagrams_sent": self.sent, "bytes_sent": self.bytes, "send_errors": self.errors,
                "wall_s": round(wall, 2), "rate_hz": round(self.sent / wall, 1) if wall > 0 else None,
                "by_kind": dict(self.gen.counts), "nonfinite_setpoints_generated": self.gen.nonfinite_setpoints}

    def close(self) -> None:
        self.sock.close()


# ---------------------------------------------------------------------- campaign vs the simulator
def run_sim_campaign(frames: int = 20_000, seed: int = 0, rate: float = 5000.0, alt_m: float = 2.0,
                     signing: bool = False, max_wall_s: float = 1800.0, weights=None, log=None) -> dict:
    """Fuzz a simulator process while a pilot hovers it; see the module docstring."""
    from sim_bridge.pilot import HoverPilot

    say = log or (lambda *a: None)
    pilot_port, sim_port = free_udp_port(), free_udp_port()
    tmp = Path(tempfile.mkdtemp(prefix="fuzz_"))
    stats_path, err_path = tmp / "sim_stats.json", tmp / "sim_stderr.txt"
    key = None
    cmd = [sys.executable, "-m", "sim_bridge", "--clock", "realtime", "--no-gcs", "--seed", str(seed),
           "--link", f"udpout:127.0.0.1:{pilot_port}", "--bind", str(sim_port), "--stats-json", str(stats_path),
           "--duration", str(max_wall_s + 120)]
    if signing:
        from companion.base.security import generate_key_file, load_key_file

        kf = tmp / "fuzz.key"
        generate_key_file(kf)
        key = load_key_file(kf)
        cmd += ["--signing-key-file", str(kf)]
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))
    result: dict = {"target": "sim", "frames_requested": frames, "seed": seed, "signing": signing}
    errf = open(err_path, "w")
    proc = subprocess.Popen(cmd, env=env, stderr=errf, stdout=subprocess.DEVNULL)
    pilot = HoverPilot(f"udpin:127.0.0.1:{pilot_port}", alt_m=alt_m, signing_key=key)
    sender = None
    try:
        pilot.start()
        ok = pilot.wait_hover(timeout=40.0, alive=lambda: proc.poll() is None)
        result["hover_reached"] = ok
        if not ok:
            raise RuntimeError(f"the pilot never reached the hover (sim alive: {proc.poll() is None}, "
                               f"pilot: {pilot.summary()})")
        say(f"hovering at {pilot.alt:.2f} m; fuzzing {frames} frames at {rate:g}/s")
        pilot.mark()
        gen = FuzzGenerator(seed, weights=weights)
        sender = FuzzSender(("127.0.0.1", sim_port), gen, rate)
        sres = sender.run(frames, max_wall_s, should_stop=lambda: proc.poll() is not None)
        result["fuzz"] = sres
        time.sleep(2.0)  # let the flight settle after the stream
        fl = pilot.summary(since_mark=True)
    finally:
        pilot.stop()
        crashed_before = proc.poll() is not None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        errf.close()
        if sender is not None:
            sender.close()
    stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    hang = fl["max_heartbeat_gap_s"] > 2.5 or fl["max_attitude_gap_s"] > 1.0
    result.update({
        "frames_sent": result["fuzz"]["datagrams_sent"],
        # what reached the simulator's socket (the kernel drops datagrams when its buffer is full)
        "sim_datagrams_received": stats.get("onboard.rx_datagrams"),
        "pilot_datagrams_sent": pilot.datagrams_sent,
        "crashes": int(crashed_before or proc.returncode != 0),
        "sim_exit_code": proc.returncode,
        "hangs": int(hang),
        "flight_continued": bool(fl["armed"] and fl["offboard"] and not fl["failsafe_seen"]
                                 and abs(fl["alt_m"] - alt_m) < 1.0),
        "flight": fl,
        "loop_rate_hz": {"attitude_mean": fl["attitude_rate_hz"], "attitude_min_1s": fl["attitude_min_1s_hz"],
                         "nominal": 100.0, "sim_steps": stats.get("steps")},
        "nan_setpoints_seen": stats.get("nonfinite_setpoints", 0),
        "nan_setpoints_sent": result["fuzz"]["nonfinite_setpoints_generated"],
        "sim_counters": {k: v for k, v in stats.items() if not k.startswith("dropped_")},
        "handler_errors": stats.get("handler_errors", 0),
        "sim_stderr_tail": err_path.read_text()[-1500:] if err_path.exists() else "",
    })
    return result
