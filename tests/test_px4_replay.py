"""Replays of what real PX4 v1.15.4 SITL (SIH) sent on its onboard link (no firmware needed).

``data/px4_sih_boot.tlog.gz``: 10 s of datagrams as they arrived (tlog framing: 8-byte arrival
time in microseconds, then the datagram), from 29 to 39 s after PX4 started: HEARTBEAT,
SYS_STATUS, EXTENDED_SYS_STATE, LOCAL_POSITION_NED (from the start), ATTITUDE (only from ~35 s,
once PX4's estimator has settled), and PX4's messages outside pymavlink's common dialect (EVENT,
CURRENT_EVENT_SEQUENCE, ...). system_status goes 0 (UNINIT) -> 3 (STANDBY) at ~37 s. The
companion that exited 11 ("no ATTITUDE within 5 s") had met exactly this.
"""
import gzip
import math
import struct
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from companion.app.link import Link
from companion.app.telemetry import AutopilotState, MeasurementAssembler

DATA = Path(__file__).parent / "data" / "px4_sih_boot.tlog.gz"


def _datagrams():
    raw = gzip.decompress(DATA.read_bytes())
    out, i = [], 0
    while i < len(raw):
        (t_us,) = struct.unpack(">Q", raw[i:i + 8])
        n = raw[i + 9]  # MAVLink 2 frame: 0xFD, payload length, ... (one frame per datagram here)
        size = 12 + n + (13 if raw[i + 10] & 1 else 0)
        out.append((t_us / 1e6, raw[i + 8:i + 8 + size]))
        i += 8 + size
    return out


class _Datagrams:
    datagram = True

    def fileno(self):
        return None

    def read(self):
        return b""

    def write(self, buf):
        pass

    def close(self):
        pass


def _msgid(frame: bytes) -> int:
    return frame[7] | frame[8] << 8 | frame[9] << 16


@pytest.fixture(scope="module")
def grams():
    return _datagrams()


def test_link_dispatches_every_px4_frame_and_counts_unknown_ids_apart(grams):
    link = Link(transport=_Datagrams())
    got = Counter()
    link.on_any(lambda m: got.update([m.get_type()]))
    for t, d in grams:
        link.rx_time = t
        link.feed(d)
    ids = Counter(_msgid(d) for _, d in grams)
    assert got["ATTITUDE"] == ids[30] > 300 and got["LOCAL_POSITION_NED"] == ids[32] > 250
    assert got["HEARTBEAT"] == ids[0]
    unknown = sum(v for k, v in ids.items() if k in (8, 380, 410, 411, 436))
    assert link.counters["unknown_messages"] == unknown > 0
    assert link.counters.get("bad_frames", 0) == 0 and link.counters.get("truncated_frames", 0) == 0
    # the same bytes in one read (a serial port or a batching transport): the same messages
    link2 = Link(transport=_Datagrams())
    got2 = Counter()
    link2.on_any(lambda m: got2.update([m.get_type()]))
    link2.transport.datagram = False
    link2.feed(b"".join(d for _, d in grams))
    assert got2 == got


def test_autopilot_state_shows_boot_then_ready(grams):
    """UNINIT while ATTITUDE is missing (the companion waits, ready_timeout_s), STANDBY later."""
    link = Link(transport=_Datagrams())
    ap = AutopilotState()
    link.on("HEARTBEAT", lambda hb: ap.on_heartbeat(hb, 0.0))
    link.on("SYS_STATUS", ap.on_sys_status)
    first_att = None
    states = []
    for t, d in grams:
        link.feed(d)
        if first_att is None and _msgid(d) == 30:
            first_att = (t, ap.ready, ap.heartbeat.system_status)
        if ap.heartbeat is not None and (not states or states[-1][1] != ap.heartbeat.system_status):
            states.append((t, ap.heartbeat.system_status))
    assert [s for _, s in states] == [0, 3]
    t_ready = states[1][0]
    assert first_att is not None and first_att[1] is False and first_att[2] == 0  # ATTITUDE before ready
    assert first_att[0] - grams[0][0] > 5.0  # more than the 5 s the companion used to wait
    assert t_ready > first_att[0]
    assert ap.ready


def test_clock_follows_px4_sitl_and_rows_fall_on_the_grid(grams):
    """PX4 SITL's clock (lockstep with SIH) runs ~1.4 % slower than the wall here: the estimate of
    the autopilot clock follows it, so the age of the newest attitude stays a few ms (a fixed
    offset with a slow creep made it grow ~14 ms per second: stale after 7 s). Positions and
    attitudes, stamped 4-8 ms apart by PX4, share rows on the 10 ms grid (none dropped as late
    by an estimator that steps 10 ms)."""
    link = Link(transport=_Datagrams())
    a = MeasurementAssembler()
    a.clock_check = True
    now = {"t": 0.0}
    link.on("ATTITUDE", lambda m: a.on_attitude(m, now["t"]))
    link.on("LOCAL_POSITION_NED", lambda m: a.on_position(m, now["t"]))
    ages, rows = [], []
    for t, d in grams:
        now["t"] = t
        link.feed(d)
        if _msgid(d) == 30 and a.att is not None:
            if a.grid_ms is None:  # the flight starts at the first attitude (as the runner does)
                a.grid_ms, a.grid_t0_ms = 10.0, float(a.att.time_boot_ms)
                a.drop_rows()
            ages.append((t, a.ap_now_ms(t) - a.att.time_boot_ms))
            rows += a.take_rows(a.ap_now_ms(t), 5.0)
    t_att0 = ages[0][0]
    late = [age for t, age in ages if t > t_att0 + 2.0]  # once the rate estimate has its window
    assert len(late) > 150 and max(late) < 30.0, max(late)
    assert 0.95 < a.clock_rate < 1.0
    times = np.array([t for t, _ in rows], float)
    assert np.all(np.diff(times) >= 10.0 - 1e-9)  # one row per 10 ms instant at most
    with_pos = sum(math.isfinite(r[6]) for _, r in rows)
    n_pos = sum(1 for _, d in grams if _msgid(d) == 32 and _ > t_att0)
    assert with_pos >= 0.9 * n_pos, (with_pos, n_pos)
