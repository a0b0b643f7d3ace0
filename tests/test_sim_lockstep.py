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


def test_a_setpoint_answering_a_state_the_plant_has_left_steps_nothing():
    """Lockstep is one step per state: a setpoint stamped with the time of the newest state steps
    the plant, a second one with the same stamp (a re-send, a late answer) is only the held
    command (``late_setpoints``), and an unstamped one steps the plant as it comes."""
    from sim_bridge.pilot import HOVER_CONTROL

    port = free_udp_port()
    cl = Client(f"udpin:127.0.0.1:{port}")
    try:
        # a fallback of 5 s: no wall-clock step of the simulator's own comes into this test
        with SimThread(f"udpout:127.0.0.1:{port}", fallback_s=5.0) as st:
            last = lockstep_flight(cl, n_steps=20)[-1][0]
            steps = st.sim.steps
            c = [HOVER_CONTROL] * 6 + [0.0, 0.0]
            for k in range(2):  # the answer to state `last`, then the same answer again
                cl.send(cl.mav.set_actuator_control_target_encode(last * 1000, 0, 1, 1, [v + 0.01 * k for v in c]))
            m = cl.recv("ATTITUDE", 2.0, cond=lambda a: a.time_boot_ms > last)
            assert m is not None and m.time_boot_ms == last + 10
            assert cl.recv("ATTITUDE", 0.3, cond=lambda a: a.time_boot_ms > last + 10) is None
            assert st.sim.steps == steps + 1 and st.sim.counters["late_setpoints"] == 1, st.sim.stats()
            assert abs(st.sim.setpoint.controls[0] - (HOVER_CONTROL + 0.01)) < 1e-6  # the held command
            cl.actuators(c)  # unstamped
            m = cl.recv("ATTITUDE", 2.0, cond=lambda a: a.time_boot_ms > last + 10)
            assert m is not None and m.time_boot_ms == last + 20 and st.sim.steps == steps + 2
    finally:
        cl.close()
