"""sim_bridge.fuzz: the generator's kinds, a 20k-frame in-process run through the simulator's
parser and handlers, and a short seeded campaign against a simulator process."""
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink


from companion.base.config import load
from sim_bridge import control as ctl
from sim_bridge.fuzz import ACTIONABLE, FuzzGenerator, run_sim_campaign
from sim_bridge.link import VehicleLink
from sim_bridge.settings import LinkConfig, SimBridgeConfig
from sim_bridge.simulator import Simulator


def _parse(buf):
    p = mavlink.MAVLink(None)
    p.robust_parsing = True
    return p.parse_buffer(buf) or []


def test_seeded_and_every_kind_present():
    a = [d for _, d in FuzzGenerator(11).frames(3000)]
    b = [d for _, d in FuzzGenerator(11).frames(3000)]
    c = [d for _, d in FuzzGenerator(12).frames(3000)]
    assert a == b and a != c
    g = FuzzGenerator(11)
    kinds = {k for k, _ in g.frames(5000)}
    assert kinds == set(g.kinds)


def test_kinds_are_what_they_claim():
    g = FuzzGenerator(3)
    for _ in range(200):
        assert all(m.get_type() == "BAD_DATA" for m in _parse(g.bad_crc()))
        u = _parse(g.unknown_id())
        assert len(u) == 1 and (u[0].get_type().startswith("UNKNOWN") or u[0].get_type() == "BAD_DATA")
        ms = _parse(g._benign())
        assert len(ms) == 1 and ms[0].get_type() not in ACTIONABLE
        for v1 in (False, True):
            ms = _parse(g.extreme(v1=v1))
            assert len(ms) == 1 and ms[0].get_type() != "BAD_DATA"
            m = ms[0]
            if v1:
                assert m.get_msgbuf()[0] == 0xFE
            t = m.get_type()
            # every setpoint of this kind must be refused by a correct receiver
            if t == "SET_ACTUATOR_CONTROL_TARGET":
                with pytest.raises(ctl.SetpointError):
                    if m.group_mlx in (1, 2, 3):
                        assert not all(map(math.isfinite, m.controls))
                        raise ctl.SetpointError("non-finite")
                    ctl.parse_actuator_target(m.group_mlx, list(m.controls), 6)
            elif t == "SET_ATTITUDE_TARGET":
                with pytest.raises(ctl.SetpointError):
                    ctl.parse_attitude_target(m.type_mask, list(m.q), [m.body_roll_rate, m.body_pitch_rate,
                                                                       m.body_yaw_rate], m.thrust)
            elif t == "PARAM_SET":
                assert not math.isfinite(m.param_value)
    comp = FuzzGenerator(3, profile="to_companion")
    ms = [m for _ in range(300) for m in _parse(comp.extreme())]
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 1 for m in ms)
    att = [m for m in ms if m.get_type() == "ATTITUDE"]
    assert att and any(not all(map(math.isfinite, (m.roll, m.pitch, m.yaw, m.rollspeed))) for m in att)


class _Null:
    def write(self, b):
        pass

    def recv(self, n=None):
        return b""

    def close(self):
        pass


def test_20k_frames_in_process_change_nothing():
    """Through the simulator's own parser and handlers: no handler error, no state change."""
    settings = SimBridgeConfig(onboard=LinkConfig(url="udpout:127.0.0.1:9"), gcs=None)
    link = VehicleLink("onboard", "fake", transport=_Null(), datagram=True)
    sim = Simulator(settings, load("vehicle", settings.vehicle), None, [link])
    g = FuzzGenerator(2024)
    for _, d in g.frames(20_000):
        for m in link.feed(d):
            sim.handle(link, m)
    st = sim.stats()
    assert st.get("handler_errors", 0) == 0
    assert not sim.vehicle.armed and sim.vehicle.mode_name == "AUTO.LOITER"
    assert sim.setpoint is None and st.get("setpoints", 0) == 0
    assert st["nonfinite_setpoints"] >= g.nonfinite_setpoints > 500
    assert not sim.plant.faults.extra.any() and sim.params["COM_OF_LOSS_T"] == 1.0
    assert np.all(np.isfinite(sim.plant.state))
    for k in ("onboard.bad_frames", "onboard.truncated_frames", "onboard.unknown_messages", "rejected_setpoints",
              "invalid_commands", "rejected_params"):
        assert st[k] > 0, k


def test_short_seeded_campaign_against_the_simulator_process():
    r = run_sim_campaign(frames=20_000, seed=7, rate=5000.0, max_wall_s=60.0)
    assert r["frames_sent"] == 20_000
    assert r["crashes"] == 0 and r["hangs"] == 0 and r["handler_errors"] == 0, r
    assert r["flight_continued"], r["flight"]
    # (the loop rate under the fuzz, r["loop_rate_hz"], is a wall-clock figure: benchmarks/fuzz.py reports
    # it; here the flight going on without a failsafe and without a hang shows the loop kept up)
    # loopback UDP drops datagrams when the receiver falls behind (a CI run at load: 1263 of 1373
    # arrived): most must arrive, and every one that did must be refused
    assert r["nan_setpoints_sent"] > 0 and r["nan_setpoints_seen"] >= 0.5 * r["nan_setpoints_sent"], r
    c = r["sim_counters"]
    assert c["rejected_setpoints"] >= r["nan_setpoints_seen"] and c["onboard.bad_frames"] > 0, c
