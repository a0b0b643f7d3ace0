"""Lockstep determinism and the scenario's faults on the wire."""
import math

import numpy as np

from companion.base.net import free_udp_port
from sim_bridge.peer import Client
from tests.harness.sim import SimThread, lockstep_flight


def _run(tmp_path, tag, scenario="sim_faults.yaml", n=400):
    port = free_udp_port()
    gt = tmp_path / f"gt_{tag}.csv"
    cl = Client(f"udpin:127.0.0.1:{port}")
    try:
        with SimThread(f"udpout:127.0.0.1:{port}", scenario=scenario, ground_truth=gt) as st:
            att = lockstep_flight(cl, n_steps=n)
            stats = st.sim.stats()
    finally:
        cl.close()
    return gt.read_text(), att, stats


def test_two_runs_same_seed_identical_ground_truth(tmp_path):
    a, att_a, _ = _run(tmp_path, "a")
    b, att_b, _ = _run(tmp_path, "b")
    assert len(a.splitlines()) >= 400
    assert a == b
    assert [x[1:] for x in att_a] == [x[1:] for x in att_b]
    # the scenario's 30 % loss on motor 1 from t = 2 s is in the ground truth
    rows = [r.split(",") for r in a.splitlines()]
    head = rows[0]
    th1 = head.index("theta1")
    t_col = [float(r[0]) for r in rows[1:]]
    thetas = [float(r[th1]) for r in rows[1:]]
    assert all(th == 0.0 for t, th in zip(t_col, thetas) if t < 1.999)
    assert all(th == 0.3 for t, th in zip(t_col, thetas) if t > 2.001)


def test_sensor_faults_show_on_the_wire(tmp_path):
    port = free_udp_port()
    cl = Client(f"udpin:127.0.0.1:{port}")
    rolls, yaws = [], []
    try:
        with SimThread(f"udpout:127.0.0.1:{port}", scenario="sim_faults.yaml") as st:
            lockstep_flight(cl, n_steps=20, climb=0.0)
            while st.sim.plant.t < 3.7:
                cl.actuators([0.0] * 6)  # motors off: the vehicle sits on the ground, level
                m = cl.recv("ATTITUDE", 2.0)
                assert m is not None
                t = st.sim.plant.t
                rolls.append((t, m.roll))
                yaws.append((t, m.yaw))
            stats = st.sim.stats()
    finally:
        cl.close()
    # roll spike of beta sigma = 0.5 rad every 10 samples from 0.5 s, noise 1 mrad otherwise
    spikes = [r for t, r in rolls if t > 0.55 and abs(r) > 0.4]
    assert 15 <= len(spikes) <= 40
    # psi bias +0.2 rad from 1 s: PX4's yaw is -psi
    late = [y for t, y in yaws if 1.1 < t < 3.0]
    assert abs(np.median(late) + 0.2) < 0.01
    assert abs(np.median([y for t, y in yaws if t < 0.9])) < 0.01
    # x dropout 3.0-3.5 s: LOCAL_POSITION_NED is not sent (30 Hz -> ~15 missing)
    assert 12 <= stats.get("dropped_LOCAL_POSITION_NED", 0) <= 17
    assert stats.get("dropped_ATTITUDE", 0) == 0
