"""The same MAVLink exchanges against sim-bridge and against real PX4 v1.15.4 SITL (SIH), with
the differences printed.

    python benchmarks/px4_diff.py                 # both (PX4 from ../shared/px4/v1.15.4, instance 23)
    python benchmarks/px4_diff.py --only sim      # sim-bridge alone (no firmware needed)
    python benchmarks/px4_diff.py --json out.json

Each exchange is what a companion or ground station does: heartbeat fields and rate, the default
onboard streams and their rates, SET_MESSAGE_INTERVAL (HEARTBEAT, a stream, an unknown id, a
stream sim-bridge did not send), REQUEST_MESSAGE (which comes first: the message or its ACK),
an unknown command, ARM_DISARM with param1 = 2, readiness after boot (system_status), arming
without a setpoint stream, forced arming in AUTO.LAND, OFFBOARD entry disarmed and armed with
body-rate setpoints, the ODOMETRY frame, the offboard-loss failsafe (time, mode, status), landing
(landed states, disarm, the mode after), takeoff while disarmed, parameters (read, unknown name,
list count), COM_DISARM_PRFLT in OFFBOARD. Each row is marked ``same`` or ``DIFF``; which
differences a companion notices, and why the ones left stay, is in docs/sim_bridge.md.

sim-bridge runs as a child process in real time (it is the bundled hexacopter, hover thrust 0.31;
PX4 SIH's quadrotor hovers at 0.49, so each climbs at its own thrust).
"""
from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from collections import Counter
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from companion.base import px4  # noqa: E402

RESULT = {e: v.name.removeprefix("MAV_RESULT_") for e, v in mavlink.enums["MAV_RESULT"].items()}
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # DO_SET_MODE param1: param2/3 are PX4's main/sub mode
ARM, SET_MODE = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE
INTERVAL, REQUEST = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE
FORCE = 21196  # ARM_DISARM param2: PX4's "force" (arm or disarm whatever the checks say)
LANDED = (mavlink.MAV_LANDED_STATE_ON_GROUND, mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_LANDING)


def mode_name(custom_mode: int) -> str:
    return px4.mode_name(*px4.decode_custom_mode(custom_mode))


class Peer:
    """A raw MAVLink client on one UDP socket: every message time-stamped and kept in order."""

    def __init__(self, listen_port: int, target_sys: int, greet: tuple[str, int] | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("0.0.0.0", listen_port))
        self.sock.settimeout(0.01)
        self.dest = greet
        self.target = (target_sys, 1)
        peer = self

        class _W:
            def write(self, b):
                if peer.dest is not None:
                    peer.sock.sendto(b, peer.dest)

        self.mav = mavlink.MAVLink(_W(), 245, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)  # a companion's ids
        self.mav.robust_parsing = True
        self.log: list[tuple[float, object]] = []  # (monotonic, message)
        self.hb = None
        self._last_hb = 0.0

    def pump(self, dur: float) -> None:
        t_end = time.monotonic() + dur
        while True:
            now = time.monotonic()
            if now - self._last_hb >= 1.0:
                self.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                        mavlink.MAV_STATE_ACTIVE)
                self._last_hb = now
            try:
                data, addr = self.sock.recvfrom(65535)
            except (socket.timeout, BlockingIOError):
                data = None
            except ConnectionRefusedError:
                data = None
            if data:
                if self.dest is None:
                    self.dest = addr
                for m in self.mav.parse_buffer(data) or []:
                    if m.get_srcSystem() != self.target[0]:
                        continue
                    self.log.append((time.monotonic(), m))
                    if m.get_type() == "HEARTBEAT":
                        self.hb = m
            if time.monotonic() >= t_end:
                return

    def mark(self) -> int:
        return len(self.log)

    def since(self, i: int, types=None) -> list:
        return [(t, m) for t, m in self.log[i:] if types is None or m.get_type() in types]

    def command(self, cmd: int, *params, wait: float = 1.0):
        """(result or None, messages seen from the send to the ACK)."""
        i = self.mark()
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.mav.command_long_send(self.target[0], self.target[1], cmd, 0, *p)
        t_end = time.monotonic() + wait
        while time.monotonic() < t_end:
            self.pump(0.01)
            for _, m in self.since(i):
                if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                    return m.result, [x.get_type() for _, x in self.since(i)]
        return None, [x.get_type() for _, x in self.since(i)]

    def rates_sp(self, thrust: float) -> None:
        self.mav.set_attitude_target_send(0, self.target[0], self.target[1],
                                          mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1, 0, 0, 0], 0, 0, 0,
                                          thrust)

    def stream_rates(self, thrust: float, dur: float, hz: float = 50.0) -> None:
        t_end = time.monotonic() + dur
        while time.monotonic() < t_end:
            self.rates_sp(thrust)
            self.pump(1.0 / hz)

    def wait_hb(self, pred, timeout: float, setpoint_thrust: float | None = None):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if setpoint_thrust is not None:
                self.rates_sp(setpoint_thrust)
            self.pump(0.02)
            if self.hb is not None and pred(self.hb):
                return self.hb
        return None

    def close(self) -> None:
        self.sock.close()


def res(r) -> str:
    return "no ACK" if r is None else RESULT.get(r, str(r))


def exchanges(p: Peer, climb_thrust: float, hover_thrust: float) -> dict:
    """Run every exchange on an autopilot that has just been connected to; returns the observations."""
    o: dict = {}
    t0 = time.monotonic()
    # the first heartbeat, however long the process takes to start on a busy machine (sim-bridge's
    # imports took over 3 s with the test suite's other workers on both cores), then 3 s of traffic
    p.wait_hb(lambda h: True, 60.0)
    p.pump(3.0)
    hbs = p.since(0, {"HEARTBEAT"})
    hb = hbs[0][1] if hbs else None
    o["heartbeat.type"] = hb.type if hb else None
    o["heartbeat.autopilot"] = hb.autopilot if hb else None
    o["heartbeat.base_mode (disarmed)"] = hb.base_mode if hb else None
    o["heartbeat.mode at start"] = mode_name(hb.custom_mode) if hb else None
    o["heartbeat.system_status at start"] = hb.system_status if hb else None
    # readiness (PX4: system_status UNINIT until the pre-flight checks pass)
    ready = p.wait_hb(lambda h: h.system_status == mavlink.MAV_STATE_STANDBY, 90.0)
    o["ready (system_status 3) after_s"] = round(time.monotonic() - t0, 0) if ready else "never (90 s)"
    # the default onboard streams, once ready (PX4 sends no ATTITUDE before its estimator settles)
    i = p.mark()
    p.pump(3.0)
    c = Counter(m.get_type() for _, m in p.since(i))
    o["streams.types (3 s)"] = len(c)
    for name in ("ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED",
                 "ODOMETRY", "SYS_STATUS", "EXTENDED_SYS_STATE", "TIMESYNC", "ALTITUDE", "SYSTEM_TIME", "VFR_HUD"):
        o[f"streams.{name}_hz"] = round(c.get(name, 0) / 3.0, 1)
    o["streams.unknown to pymavlink (EVENT etc.)"] = sum(v for k, v in c.items() if k.startswith("UNKNOWN")) > 0
    od = [m for _, m in p.since(i, {"ODOMETRY"})]
    o["ODOMETRY.child_frame_id"] = od[-1].child_frame_id if od else None
    i = p.mark()
    p.pump(4.0)
    o["heartbeat_hz"] = round(len(p.since(i, {"HEARTBEAT"})) / 4.0, 1)
    # SET_MESSAGE_INTERVAL
    o["SET_MESSAGE_INTERVAL HEARTBEAT 10 Hz"] = res(p.command(INTERVAL, mavlink.MAVLINK_MSG_ID_HEARTBEAT, 1e5)[0])
    r, _ = p.command(INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 40000)
    i = p.mark()
    p.pump(2.0)
    o["SET_MESSAGE_INTERVAL ATTITUDE 25 Hz"] = res(r)
    o["  ATTITUDE measured_hz"] = round(len(p.since(i, {"ATTITUDE"})) / 2.0, 0)
    o["SET_MESSAGE_INTERVAL ATTITUDE default (0)"] = res(p.command(INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 0)[0])
    o["SET_MESSAGE_INTERVAL unknown id 9999"] = res(p.command(INTERVAL, 9999, 1e5)[0])
    r, _ = p.command(INTERVAL, mavlink.MAVLINK_MSG_ID_SCALED_IMU, 1e5)  # not a default stream of either
    i = p.mark()
    p.pump(1.0)
    o["SET_MESSAGE_INTERVAL SCALED_IMU 10 Hz"] = res(r)
    o["  SCALED_IMU arrives"] = len(p.since(i, {"SCALED_IMU"})) > 0
    p.command(INTERVAL, mavlink.MAVLINK_MSG_ID_SCALED_IMU, -1)
    # REQUEST_MESSAGE: which comes first
    for name in ("AUTOPILOT_VERSION", "HOME_POSITION"):
        r, seen = p.command(REQUEST, getattr(mavlink, f"MAVLINK_MSG_ID_{name}"))
        got = name in seen
        o[f"REQUEST_MESSAGE {name}"] = res(r)
        o[f"  {name} before its ACK"] = got
        if not got:
            p.pump(0.3)
    o["REQUEST_MESSAGE unknown id 12345"] = res(p.command(REQUEST, 12345)[0])
    o["unknown command 31010"] = res(p.command(31010)[0])
    # parameters
    for name in ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DISARM_PRFLT", "NO_SUCH_PARAM"):
        i = p.mark()
        p.mav.param_request_read_send(p.target[0], p.target[1], name.encode(), -1)
        p.pump(0.5)
        pv = [m for _, m in p.since(i, {"PARAM_VALUE"}) if m.param_id == name]
        if not pv:
            o[f"param {name}"] = "no answer"
        else:
            v = pv[0]
            val = v.param_value
            if v.param_type == mavlink.MAV_PARAM_TYPE_INT32:
                import struct
                val = struct.unpack("<i", struct.pack("<f", v.param_value))[0]
            o[f"param {name}"] = f"{val:g} (type {v.param_type})"
    # arming: param1 = 2, no setpoints, forced in AUTO.LAND
    r, _ = p.command(ARM, 2)
    p.pump(1.0)
    o["ARM_DISARM param1=2"] = res(r)
    o["  armed after param1=2"] = bool(p.hb.base_mode & ARMED)
    if p.hb.base_mode & ARMED:
        p.command(ARM, 0, FORCE)
        p.pump(1.0)
    o["NAV_TAKEOFF disarmed"] = res(p.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan"))[0])
    p.pump(1.0)
    o["DO_SET_MODE AUTO.LAND disarmed"] = res(p.command(SET_MODE, CUSTOM, px4.Main.AUTO, px4.AutoSub.LAND)[0])
    p.pump(1.2)
    r, _ = p.command(ARM, 1, FORCE)
    p.pump(1.2)
    o["forced ARM (21196) in AUTO.LAND"] = res(r)
    o["  armed after forced arm"] = bool(p.hb.base_mode & ARMED)
    if p.hb.base_mode & ARMED:
        p.command(ARM, 0, FORCE)
        p.pump(1.0)
    p.command(SET_MODE, CUSTOM, px4.Main.AUTO, px4.AutoSub.LOITER)  # Hold
    p.pump(1.5)
    # OFFBOARD disarmed without setpoints
    r, _ = p.command(SET_MODE, CUSTOM, px4.Main.OFFBOARD, 0)
    p.pump(1.5)
    o["DO_SET_MODE OFFBOARD disarmed, no setpoints"] = res(r)
    o["  mode / system_status after"] = f"{mode_name(p.hb.custom_mode)} / {p.hb.system_status}"
    o["ARM in OFFBOARD without setpoints"] = res(p.command(ARM, 1)[0])
    p.pump(1.2)
    if p.hb.base_mode & ARMED:  # armed (in Hold, where the refused OFFBOARD left it)
        p.command(ARM, 0)
        p.pump(1.2)
    p.command(SET_MODE, CUSTOM, px4.Main.AUTO, px4.AutoSub.LOITER)
    p.pump(1.5)
    # armed in OFFBOARD on the ground: COM_DISARM_PRFLT (10 s) with setpoints streaming
    p.stream_rates(0.0, 1.0)
    r1, _ = p.command(SET_MODE, CUSTOM, px4.Main.OFFBOARD, 0)
    p.stream_rates(0.0, 0.3)
    r2, _ = p.command(ARM, 1)
    t_arm = time.monotonic()
    o["OFFBOARD with a rates stream (disarmed)"] = res(r1)
    o["ARM in OFFBOARD with a rates stream"] = res(r2)
    armed = p.wait_hb(lambda h: h.base_mode & ARMED, 2.0, setpoint_thrust=0.0) \
        if r2 == mavlink.MAV_RESULT_ACCEPTED else None
    dis = p.wait_hb(lambda h: not h.base_mode & ARMED, 14.0, setpoint_thrust=0.0) if armed else None
    o["  disarmed on the ground in OFFBOARD after_s"] = round(time.monotonic() - t_arm, 0) if dis else "not within 14 s"
    # a flight: arm, climb on body-rate setpoints, then stop them (offboard loss)
    p.stream_rates(0.0, 0.5)
    p.command(SET_MODE, CUSTOM, px4.Main.OFFBOARD, 0)
    p.stream_rates(0.0, 0.2)
    r, _ = p.command(ARM, 1)
    o["ARM for the flight"] = res(r)
    p.stream_rates(climb_thrust, 1.5)
    p.stream_rates(hover_thrust, 0.5)
    t_stop = time.monotonic()
    left = p.wait_hb(lambda h: px4.decode_custom_mode(h.custom_mode)[0] != px4.Main.OFFBOARD, 5.0)
    o["offboard loss: left OFFBOARD after_s"] = round(time.monotonic() - t_stop, 1) if left else "not within 5 s"
    o["  mode / system_status in the failsafe"] = f"{mode_name(left.custom_mode)} / {left.system_status}" if left else None
    # land and watch the landed states
    i = p.mark()
    o["NAV_LAND in the air"] = res(p.command(mavlink.MAV_CMD_NAV_LAND)[0])
    dis = p.wait_hb(lambda h: not h.base_mode & ARMED, 60.0)
    ls = [m.landed_state for _, m in p.since(i, {"EXTENDED_SYS_STATE"})]
    seq = [x for k, x in enumerate(ls) if k == 0 or ls[k - 1] != x]
    o["  landed_state sequence"] = seq
    o["  disarmed after landing"] = dis is not None
    p.pump(2.5)
    o["  mode after the disarm"] = mode_name(p.hb.custom_mode)
    return o


def run_sim() -> dict:
    from companion.base.net import free_udp_port
    from sim_bridge.process import SimProcess

    port = free_udp_port()
    with SimProcess(f"udpout:127.0.0.1:{port}", None, clock="realtime"):
        p = Peer(port, 1)
        try:
            return exchanges(p, climb_thrust=0.45, hover_thrust=0.31)
        finally:
            p.close()


def run_px4(instance: int) -> dict:
    from tests.harness.px4sitl import PX4Sitl

    sitl = PX4Sitl(instance)
    try:
        sitl.start()
        p = Peer(sitl.client_port, sitl.sysid, greet=("127.0.0.1", sitl.px4_port))
        try:
            return exchanges(p, climb_thrust=0.65, hover_thrust=0.49)
        finally:
            p.close()
    finally:
        sitl.stop()


def compare(sim: dict, px4: dict) -> list[tuple[str, object, object, bool]]:
    rows = []
    for k in list(dict.fromkeys([*sim, *px4])):
        a, b = sim.get(k), px4.get(k)
        same = a == b
        num = isinstance(a, (int, float)) and isinstance(b, (int, float))
        if num and k.endswith("_hz"):
            same = abs(a - b) <= 0.15 * max(abs(a), abs(b), 1.0)
        elif num and k.endswith("after_s") and not k.startswith("ready"):
            same = abs(a - b) <= 1.5  # seen through a 1 Hz heartbeat
        elif k.endswith("landed_state sequence") and a and b:
            same = a[-1] == b[-1] and set(a) <= set(LANDED) and set(b) <= set(LANDED)  # when IN_AIR ends is timing
        rows.append((k, a, b, same))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", choices=["sim", "px4"], default=None)
    ap.add_argument("--instance", type=int, default=23, help="PX4_INSTANCE of the PX4 started here (default 23)")
    ap.add_argument("--json", default=None, help="write the observations and differences here")
    a = ap.parse_args(argv)
    sim = run_sim() if a.only in (None, "sim") else {}
    px4 = {}
    if a.only in (None, "px4"):
        try:
            px4 = run_px4(a.instance)
        except BaseException as err:  # the firmware missing (a pytest skip from the helper) or failing
            if type(err).__name__ not in ("Skipped", "AssertionError"):
                raise
            print(f"PX4: {err}", file=sys.stderr)
            if a.only == "px4":
                return 2
    rows = compare(sim, px4)
    w = max(len(r[0]) for r in rows)
    print(f"{'exchange':{w}}  {'sim-bridge':>28}  {'PX4 v1.15.4 SIH':>28}")
    for k, x, y, same in rows:
        print(f"{k:{w}}  {str(x):>28}  {str(y):>28}  {'same' if same else 'DIFF'}")
    n = sum(not r[3] for r in rows)
    print(f"{n} of {len(rows)} differ", file=sys.stderr)
    if a.json:
        Path(a.json).write_text(json.dumps({"sim_bridge": sim, "px4": px4,
                                            "differences": [r[0] for r in rows if not r[3]]}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
