"""The live loop's MAVLink work per step, in-process: telemetry in, setpoint out (no simulator).

Times, per call, (1) one ATTITUDE datagram read into the companion's ``Link`` (parsed, written
to the tlog, filtered, dispatched to the ``MeasurementAssembler`` with its clock estimator on,
as in real time), (2) the same for LOCAL_POSITION_NED, (3) a motor setpoint encoded and sent
over UDP loopback to a socket of this process, and prints the medians in microseconds, each
measured ``hot`` (calls back to back) and ``cold`` (after ``--gap-ms`` of other Python work on the
core, as a live step runs after the wait for its telemetry: on a shared machine the caches are
then partly someone else's). Runs the checkout it is started from, or ``PYTHONPATH``'s: compare
two checkouts in one session by running it with each.

    python benchmarks/loop_io.py [--reps 3000] [--gap-ms 2] [--pin 1] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path

if "PYTHONPATH" not in os.environ:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.app.link import Link, UdpInTransport  # noqa: E402
from companion.app.outputs import MotorOutput  # noqa: E402
from companion.app.settings import ThrustCurve  # noqa: E402
from companion.app.telemetry import MeasurementAssembler  # noqa: E402
from companion.base.security import Allowlist, LinkPolicy  # noqa: E402


class _Feed:
    """A datagram transport whose reads are the frames given (one per read)."""
    datagram = True

    def __init__(self, out_sock, dest):
        self.frames, self.sock, self.dest = [], out_sock, dest

    def fileno(self):
        return None

    def read(self):
        return self.frames.pop() if self.frames else b""

    def write(self, buf):
        self.sock.sendto(buf, self.dest)

    def close(self):
        pass


def _spin(seconds: float) -> None:
    t_end = time.perf_counter() + seconds
    x = 0
    while time.perf_counter() < t_end:
        x += 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=3000)
    ap.add_argument("--gap-ms", type=float, default=2.0, help="other work before each 'cold' call [ms]")
    ap.add_argument("--pin", type=int, default=None, metavar="CORE")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.reps < 10 or not 0 <= a.gap_ms <= 100:
        ap.error(f"--reps {a.reps} (at least 10) / --gap-ms {a.gap_ms} (0..100)")
    if a.pin is not None:
        os.sched_setaffinity(0, {a.pin})
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tr = _Feed(out, sink.getsockname())
    tmp = tempfile.mkdtemp()
    link = Link(transport=tr, sysid=1, compid=191, tlog_path=Path(tmp) / "io.tlog",
                policy=LinkPolicy(None, Allowlist.parse(["1:1"])))
    link.accept = (1, 1)
    meas = MeasurementAssembler()
    link.on("ATTITUDE", lambda m: meas.on_attitude(m, link.rx_time))
    link.on("LOCAL_POSITION_NED", lambda m: meas.on_position(m, link.rx_time))
    motors = MotorOutput(link, (1, 1), ThrustCurve(min_n=0.0, max_n=8.5, k=0.3), 6)
    ap_mav = mavlink.MAVLink(None, 1, 1)
    t0 = time.monotonic()
    k = [0]

    def frame(kind: str) -> bytes:
        k[0] += 1
        ms = 1000 + 10 * k[0]
        if kind == "att":
            m = ap_mav.attitude_encode(ms, 0.01, -0.02, 0.3 + 1e-4 * k[0], 0.01, 0.02, 0.03)
        else:
            m = ap_mav.local_position_ned_encode(ms, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3)
        buf = m.pack(ap_mav)
        ap_mav.seq = (ap_mav.seq + 1) % 256
        return buf

    def receive(kind):
        tr.frames.append(frame(kind))
        # the autopilot clock and the wall advance together (the clock estimator sees a live link)
        link.rx_time = t0 + 0.01 * k[0]
        link.feed(tr.read())

    u = np.array([4.1, 4.2, 4.0, 3.9, 4.3, 4.05])
    parts = {"ATTITUDE in": lambda: receive("att"), "LOCAL_POSITION_NED in": lambda: receive("pos"),
             "setpoint out (UDP)": lambda: motors.send(u)}
    res = {}
    for name, fn in parts.items():
        for mode in ("hot", "cold"):
            ts = []
            for _ in range(a.reps):
                if mode == "cold":
                    _spin(a.gap_ms / 1000.0)
                s = time.perf_counter()
                fn()
                ts.append(time.perf_counter() - s)
                meas.rows.clear()  # in flight the step takes the rows (they would pile up to 200 here)
                try:
                    while True:
                        sink.recv(4096)
                except BlockingIOError:
                    pass
            res.setdefault(name, {})[mode] = round(statistics.median(ts) * 1e6, 2)
    rows = link.counters["rx_packets"]
    info = {"us_median": res, "messages_dispatched": int(rows), "reps": a.reps, "gap_ms": a.gap_ms, "pin": a.pin,
            "load_average": os.getloadavg(), "companion": str(Path(sys.modules["companion"].__file__).parents[1])}
    if a.json:
        print(json.dumps(info, indent=2))
    else:
        print(f"{info['companion']}: load {', '.join(f'{x:.2f}' for x in info['load_average'])}")
        for name, d in res.items():
            print(f"  {name:24s} hot {d['hot']:7.1f} us   cold (after {a.gap_ms:g} ms of other work) {d['cold']:7.1f} us")
    link.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
