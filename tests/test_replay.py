"""``sim-bridge --replay``: the recorded flight in place of the plant, unit and end to end with
``companion run`` in lockstep on the trimmed log in tests/data/ulog/."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from companion.app.logs import read_log
from companion.base.net import free_udp_port
from sim_bridge.process import SimProcess
from tests.harness.processes import CompanionProcess, companion_args, read_events
from companion.sources import ulog as ul
from sim_bridge.replay import ReplayPlant

LOG = Path(__file__).parent / "data" / "ulog" / "sample_12s.ulg"
TIMEOUT = 240  # generous: two processes on a busy 2-core machine


def test_replay_plant_follows_the_log():
    flight = ul.load(LOG)
    p = ReplayPlant(flight, 6)
    y0 = p.measure()
    assert np.all(np.isfinite(y0)) and p.fresh_streams == ()  # before the first step: the log's first values
    fresh = flight.fresh
    seen_att = seen_pos = 0
    for k in range(1, 400):
        p.step(np.full(6, 3.0), 0.01)
        y = p.measure()
        assert np.isfinite(y[0]) == fresh[k, 0] and np.isfinite(y[6]) == fresh[k, 6], k
        if fresh[k, 0]:
            assert y[0] == flight.y[k, 0] and np.isfinite(y[1])  # rates held from their latest sample
            assert "ATTITUDE" in p.fresh_streams
            seen_att += 1
        if fresh[k, 6]:
            assert y[8] == flight.y[k, 8] and "LOCAL_POSITION_NED" in p.fresh_streams
            seen_pos += 1
    assert seen_att > 300 and 35 <= seen_pos <= 45, (seen_att, seen_pos)
    assert len(p.commands) == 399 and p.commands[-1][1].tolist() == [3.0] * 6  # received, not flown
    for _ in range(flight.y.shape[0]):
        p.step(np.zeros(6), 0.01)
    assert p.ended and not p.sensors_ok() and np.all(np.isnan(p.measure())) and p.fresh_streams == ()


def test_replay_bad_file_is_a_clear_error(tmp_path, capsys):
    from sim_bridge.cli import main

    bad = tmp_path / "x.ulg"
    bad.write_bytes(b"not a log at all" * 100)
    assert main(["--replay", str(bad), "--no-gcs", "--link", "udpout:127.0.0.1:9", "--bind", "0"]) == 2
    err = capsys.readouterr().err
    assert "--replay" in err and "x.ulg" in err and "not a readable ULog" in err


def test_companion_run_on_the_replay(tmp_path):
    """The companion connects to the replay, goes through its sequence (OFFBOARD, arm, flight)
    in lockstep, and logs its screening flags and fault estimates on the real measurements."""
    port = free_udp_port()
    out = tmp_path / "run"
    gt = tmp_path / "replay_gt.csv"
    with SimProcess(f"udpout:127.0.0.1:{port}", None, log_path=tmp_path / "sim.log",
                    extra=["--replay", str(LOG), "--ground-truth", str(gt), "-v"]):
        with CompanionProcess(companion_args(f"udpin:127.0.0.1:{port}", "app_hover", out, "--clock", "lockstep",
                                             "--duration", "2"), log_path=tmp_path / "comp.log") as c:
            rc = c.wait(TIMEOUT)
    events = [e["event"] for e in read_events(out)]
    logs = f"events {events}; companion log tail: {(tmp_path / 'comp.log').read_text()[-1500:]}"
    assert "streams" in events and "offboard" in events and "takeoff" in events, logs
    s = json.loads((out / "summary.json").read_text())
    sig = read_log(out / "signals.csv")
    n = len(sig["t_s"])
    assert n > 300, (n, logs)
    th = np.column_stack([sig[f"theta_hat{i}"] for i in range(1, 7)])
    assert np.all(np.isfinite(th)), logs
    assert np.all(np.isfinite(sig["flags"])), logs
    # the measurements the companion logged are the log's: z about -0.1 m (NED 0.1 m), y exactly 0
    z = sig["y_z"][np.isfinite(sig["y_z"])]
    assert z.size > 30 and np.all(np.abs(z + 0.1) < 0.02), z[:10]
    assert np.all(sig["y_y"][np.isfinite(sig["y_y"])] == 0.0)
    # the setpoints were received and logged by the replay, not flown
    with open(gt) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= n, (len(rows), n)
    assert max(float(r["u1_n"]) for r in rows) > 0.5  # the companion commanded thrust ...
    assert max(abs(float(r["z"]) + 0.1) for r in rows) < 0.02  # ... and the replayed vehicle did not move
    print(f"rc {rc}, end {s.get('end')}, {n} rows, max theta {th.max():.3f}")
