"""Known-answer tests of the companion app's pure parts: thrust curve, flight plan, measurement
assembly (freshness, timestamps, NaN on the wire), link dispatch, tlog, config validation."""
import math

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.app.link import Attitude, Link, LocalPosition
from companion.app.outputs import RatesOutput, control_to_thrust, thrust_to_control
from companion.app.plan import FlightPlan
from companion.app.settings import CompanionConfig, ThrustCurve
from companion.app.fusion import fusion_lag_ms
from companion.app.settings import TelemetrySettings
from companion.app.telemetry import MeasurementAssembler, RoundTrips
from companion.base.config import ConfigError, LemniscateRef, load
from companion.core.frames import px4_from_state
from companion.core.trajectories import Lemniscate


@pytest.mark.parametrize("k", [0.0, 0.3, 1.0])
def test_thrust_curve_inverse(k):
    c = ThrustCurve(min_n=0.5, max_n=8.0, k=k)
    u = np.linspace(0.5, 8.0, 31)
    assert np.allclose(control_to_thrust(thrust_to_control(u, c), c), u, atol=1e-9)
    out = thrust_to_control([np.nan, np.inf, -1.0, 99.0], c)
    assert np.all((out >= 0) & (out <= 1)) and np.all(np.isfinite(out))


def test_flight_plan_phases_and_continuity():
    m = Lemniscate(LemniscateRef(type="lemniscate"))
    p = FlightPlan(m, 10.0, [0.0, 0.0, 0.0], 0.0, takeoff_speed_mps=0.5, takeoff_min_s=2.0, settle_s=2.0,
                   land_speed_mps=0.5, land_below_m=0.15)
    assert p.t_takeoff == 2.0 and p.t_mission == 4.0 and p.t_land == 14.0
    assert p.t_end == pytest.approx(14.0 + (m.sample(10.0)[3] + 0.15) / 0.5)
    t = np.arange(0, p.t_end + 1, 0.01)
    r = p.sample(t)
    assert np.allclose(r[0], [0, 0, 0, 0]) and np.allclose(p.sample(p.t_mission + 3.0), m.sample(3.0))
    assert np.max(np.abs(np.diff(r[:, 1:], axis=0))) < 0.02  # no jumps (<= 2 m/s)
    assert r[-1, 3] == pytest.approx(-0.15)
    assert [p.phase(x) for x in (1, 3, 5, 15, 99)] == ["takeoff", "settle", "mission", "land", "landed"]


def test_measurement_freshness_and_timestamps():
    X = np.array([0.1, 0.2, -0.05, 0.1, 0.3, -0.2, 1.0, 0.0, 2.0, 0.0, 3.0, 0.0])
    d = px4_from_state(X)
    a = MeasurementAssembler()  # arrival times: the autopilot clock, no delay
    att = lambda ms: Attitude(ms, d["roll"], d["pitch"], d["yaw"], d["rollspeed"], d["pitchspeed"], d["yawspeed"])
    pos = lambda ms: LocalPosition(ms, *d["pos_ned"], 0.0, 0.0, 0.0)
    a.on_attitude(att(10), 0.010)
    a.on_position(pos(10), 0.010)
    y, fa, fp = a.take()
    assert fa and fp and np.allclose(y, X[[0, 1, 2, 3, 4, 5, 6, 8, 10]], atol=1e-9)
    y, fa, fp = a.take()  # nothing new: every row NaN (the estimator predicts)
    assert not fa and not fp and np.all(np.isnan(y))
    a.on_attitude(att(20), 0.020)
    y, fa, fp = a.take()  # attitude fresh, position not (a slower stream)
    assert fa and not fp and np.all(np.isfinite(y[:6])) and np.all(np.isnan(y[6:]))
    a.on_attitude(att(15), 0.021)  # back in time
    a.on_attitude(Attitude(30, math.nan, 0, 0, 0, 0, 0), 0.030)  # NaN on the wire
    a.on_position(LocalPosition(40, math.inf, 0, 0, 0, 0, 0), 0.040)
    assert a.att.time_boot_ms == 20 and a.pos.time_boot_ms == 10
    assert a.counters["old_attitude"] == 1 and a.counters["nonfinite_attitude"] == 1
    assert a.counters["nonfinite_position"] == 1
    assert a.ages_ms(120.0) == (100.0, 110.0)
    # yaw stays continuous across the +-pi wrap of PX4's yaw
    a2 = MeasurementAssembler()
    ys = []
    for k, yaw in enumerate([3.1, -3.1, -3.0]):
        a2.on_attitude(Attitude(k + 1, 0, 0, yaw, 0, 0, 0), 0.0)
        ys.append(a2.take()[0][4])
    assert np.max(np.abs(np.diff(ys))) < 0.2


def test_attitude_arrival_gaps():
    """How soon the next ATTITUDE can come (the live loop prepares its next step just before): the
    5th percentile of the new samples' arrival intervals, None until there are 20; an old sample
    arriving late is not the arrival of a new one."""
    a = MeasurementAssembler()
    rng = np.random.default_rng(3)
    arrivals = []
    for k in range(60):
        ms = 1000 + 10 * k  # the autopilot's stamps, 100 Hz
        delay = 0.004 if k % 8 == 5 else 0.001 + 0.0001 * rng.random()  # a delayed one now and then
        t = ms / 1000.0 + delay
        a.on_attitude(Attitude(ms, 0, 0, 0, 0, 0, 0), t)
        arrivals.append(t)
        if k == 19:
            assert a.attitude_gap_low_s() is None  # 19 intervals
        a.on_attitude(Attitude(ms - 5, 0, 0, 0, 0, 0, 0), t + 0.0005)  # older than the newest
    gaps = np.diff(arrivals)
    assert a.attitude_gap_low_s() == pytest.approx(sorted(gaps)[len(gaps) // 20])
    assert a.attitude_gap_low_s() == pytest.approx(0.007, abs=2e-4)  # the one after a delayed sample


class _Loop:
    """A transport that hands back what was written (datagram-like)."""
    datagram = True

    def __init__(self):
        self.buf = []

    def fileno(self):
        return None

    def read(self):
        return self.buf.pop(0) if self.buf else b""

    def write(self, b):
        self.buf.append(bytes(b))

    def close(self):
        pass


def test_a_stream_joined_mid_frame_is_not_a_bad_frame_but_later_garbage_is():
    """A serial or TCP link opened while a frame is on the wire starts with that frame's tail: the
    parser's way in (``sync_at_start``), not a corrupt frame; the same tail after a good frame is."""
    class _Stream(_Loop):
        datagram = False

    tr = _Stream()
    link = Link(transport=tr, sysid=1, compid=1)
    link.send(link.mav.heartbeat_encode(2, 12, 0, 0, 3))
    frame = tr.read()
    link.send(link.mav.attitude_encode(5, 0.1, 0.2, 0.3, 0, 0, 0))
    link.feed(frame[7:] + tr.read())
    assert link.counters["sync_at_start"] == 1 and link.counters["bad_frames"] == 0
    assert link.counters["rx_packets"] == 1, dict(link.counters)
    link.feed(frame[7:] + frame)
    assert link.counters["bad_frames"] == 1 and link.counters["sync_at_start"] == 1, dict(link.counters)
    assert link.counters["rx_packets"] == 2, dict(link.counters)


def test_link_handler_errors_are_not_fatal_and_tlog_reads(tmp_path):
    tr = _Loop()
    link = Link(transport=tr, sysid=1, compid=1, tlog_path=tmp_path / "x.tlog")
    got = []
    link.on("ATTITUDE", lambda m: 1 / 0)
    link.on("ATTITUDE", lambda m: got.append(m))
    link.send(link.mav.attitude_encode(5, 0.1, 0.2, 0.3, 0, 0, 0))
    link.send(link.mav.heartbeat_encode(13, 12, 1, 0, 3))
    link.feed(tr.read() + b"\xfd\x09garbage")  # a truncated frame after a good one
    link.feed(tr.read())
    assert len(got) == 1 and isinstance(got[0], Attitude) and got[0].time_boot_ms == 5
    assert link.counters["handler_errors"] == 1 and link.counters["rx_packets"] == 2
    link.accept = (9, 9)
    link.send(link.mav.attitude_encode(6, 0, 0, 0, 0, 0, 0))
    link.feed(tr.read())
    assert link.counters["other_sender"] == 1 and len(got) == 1
    link.close()
    mf = mavutil.mavlink_connection(str(tmp_path / "x.tlog"))
    types = []
    while (m := mf.recv_match()) is not None:
        types.append(m.get_type())
    assert types.count("ATTITUDE") == 4 and "HEARTBEAT" in types  # both directions, every packet


def test_rates_output_lead_and_limits():
    o = RatesOutput(None, (1, 1), ThrustCurve(), 6)
    x0 = np.zeros(12)
    x1 = np.zeros(12)
    x1[1] = 0.1  # phid = 0.1 rad/s after one step
    o.lead = 5.0
    p, q, r, thr = o.rates_thrust(np.full(6, 2.4525), x1, x0)
    assert p == pytest.approx(0.5) and q == 0 and r == 0 and thr == pytest.approx(2.4525 / 8)
    p, q, r, thr = o.rates_thrust(np.full(6, np.nan), np.full(12, np.nan), x0)
    assert (p, q, r) == (0, 0, 0) and thr == 0.0


def test_config_validation_names_the_key(tmp_path):
    assert load("companion").compid == 191
    f = tmp_path / "c.yaml"
    f.write_text("streams_hz: {ATTITUDE: -1}\n")
    with pytest.raises(ConfigError, match="streams_hz"):
        load("companion", f)
    f.write_text("output: servo\n")
    with pytest.raises(ConfigError, match="output"):
        load("companion", f)
    assert CompanionConfig().period_s == 0.01


def _att(t, roll=0.0):
    from companion.app.link import Attitude

    return Attitude(t, roll, 0.0, 0.0, 0.0, 0.0, 0.0)


def _pos(t, x=0.0):
    from companion.app.link import LocalPosition

    return LocalPosition(t, x, 0.0, -1.0, 0.0, 0.0, 0.0)


def test_rows_out_of_order_are_fused_in_time_order():
    """Jittered arrival: samples become rows at their own timestamps; complete rows go at once,
    incomplete ones after the lag; rows behind a handed-out one are late and counted."""
    a = MeasurementAssembler()
    a.pos_interval_ms = 20.0
    a.on_attitude(_att(1000), 1.000)
    a.on_position(_pos(1000), 1.000)
    assert [t for t, _ in a.take_rows(1000.0, 5.0)] == [1000]
    # 1010 (no position due) and 1020 (position due) arrive in reverse order, 1020's position late
    a.on_attitude(_att(1020, 0.02), 1.021)
    a.on_attitude(_att(1010, 0.01), 1.024)
    rows = a.take_rows(1024.0, 5.0)
    assert [t for t, _ in rows] == [1010]  # 1020 waits for its position
    assert rows[0][1][0] == pytest.approx(0.01) and np.isnan(rows[0][1][6])
    a.on_position(_pos(1020, 2.0), 1.027)
    rows = a.take_rows(1027.0, 5.0)
    assert [t for t, _ in rows] == [1020] and rows[0][1][0] == pytest.approx(0.02)
    assert rows[0][1][6] == pytest.approx(2.0)  # NED x -> core x
    # a lost position: row 1040 goes without it once older than the lag
    a.on_attitude(_att(1030), 1.031)
    a.on_attitude(_att(1040), 1.041)
    assert [t for t, _ in a.take_rows(1041.0, 5.0)] == [1030]
    assert [t for t, _ in a.take_rows(1046.0, 5.0)] == [1040]
    # a sample for an instant already fused is late
    a.on_attitude(_att(1035), 1.050)
    assert a.counters["late_rows"] == 1 and a.take_rows(1050.0, 5.0) == []


def test_a_row_carries_the_position_samples_vertical_velocity():
    """LOCAL_POSITION_NED's vz (down) rides in the row past the 9 channels, up in the core frame,
    and fuse() hands it to the pipeline beside the 9 channels (the vertical-drop trigger)."""
    from companion.app.fusion import fuse
    from companion.app.link import LocalPosition
    from companion.app.telemetry import VZ_COL
    from companion.core.model import NY

    a = MeasurementAssembler()
    a.pos_interval_ms = 20.0
    a.on_attitude(_att(1000), 1.000)
    a.on_position(LocalPosition(1000, 0.0, 0.0, -1.0, 0.0, 0.0, 0.7), 1.000)
    a.on_attitude(_att(1010), 1.010)
    seen = []

    class Pipe:
        def observe(self, t, y, vz=None):
            seen.append((t, len(y), vz))
            return True

    class Tel:
        fusion_lag_max_ms, fusion_lag_min_ms, fusion_lag_margin_ms = 50.0, 5.0, 5.0

    y = fuse(a, Pipe(), "lockstep", Tel(), 1010.0, 1000.0)
    assert [(t, n) for t, n, _ in seen] == [(0.0, NY), (0.01, NY)]
    assert seen[0][2] == pytest.approx(-0.7) and math.isnan(seen[1][2])  # no position sample at 1010
    assert y.shape == (NY,) and VZ_COL == NY


def test_clock_estimate_uses_the_least_delayed_samples():
    a = MeasurementAssembler()
    rng = np.random.default_rng(0)
    for k in range(400):  # autopilot clock = wall + 5 s; one-way delays 1..21 ms
        t_ms = 5000 + 10 * k
        a.on_attitude(_att(t_ms), (t_ms - 5000) / 1000.0 + 0.001 + rng.uniform(0, 0.020))
    now = (5000 + 10 * 399 - 5000) / 1000.0 + 0.030
    assert a.ap_now_ms(now) == pytest.approx(5000 + 10 * 399 + 30 - 1, abs=1.5)
    assert 15.0 < a.delay_spread_p95_ms < 21.0


def test_round_trips_give_the_delay_the_stamps_cannot_show():
    """A constant 10 ms one-way delay reads, from the stamps alone, as a clock offset: the clock
    then runs 10 ms late. Half the least TIMESYNC round trip puts it back, and the fusion lag
    waits that much longer (the rows are that much older when they arrive)."""
    a = MeasurementAssembler()
    for k in range(200):  # autopilot clock = wall + 5 s; every sample 10 ms on the way
        t_ms = 5000 + 10 * k
        a.on_attitude(_att(t_ms), (t_ms - 5000) / 1000.0 + 0.010)
    now = (10 * 199) / 1000.0 + 0.010
    assert a.ap_now_ms(now) == pytest.approx(5000 + 10 * 199, abs=0.5)  # 10 ms behind the truth
    tel = TelemetrySettings()
    lag0 = fusion_lag_ms(a, "realtime", tel)
    rt = RoundTrips()
    rng = np.random.default_rng(1)
    for k in range(60):  # 20 ms round trips plus 0-8 ms of queueing and processing
        t = 10.0 + 0.1 * k
        ts1 = rt.request(t)
        assert rt.on_timesync(123_456_000, ts1, t + 0.020 + rng.uniform(0.0, 0.008))
    assert rt.one_way_ms == pytest.approx(10.0, abs=0.5) and rt.counters["answers"] == 60
    a.link_delay_ms = rt.one_way_ms
    assert a.ap_now_ms(now) == pytest.approx(5000 + 10 * 199 + 10, abs=1.0)
    assert fusion_lag_ms(a, "realtime", tel) == pytest.approx(lag0 + rt.one_way_ms)
    assert fusion_lag_ms(a, "lockstep", tel) == 0.0
    # not answers of ours: the autopilot's own requests, unknown or repeated ts1, a stale answer
    n = rt.counters["answers"]
    assert not rt.on_timesync(0, 777, 20.0)
    assert not rt.on_timesync(5, 999_999, 20.0)
    ts1 = rt.request(20.0)
    assert rt.on_timesync(5, ts1, 20.001) and not rt.on_timesync(5, ts1, 20.002)
    late = rt.request(21.0)
    assert not rt.on_timesync(5, late, 21.0 + 2 * rt.MAX_RTT_MS / 1000.0)
    assert rt.counters["answers"] == n + 1 and rt.counters["their_requests"] == 1
    assert rt.counters["foreign_answers"] == 3
    assert RoundTrips().one_way_ms == 0.0 and RoundTrips().rtt_min_ms is None


def test_samples_that_do_not_fit_the_clock_are_dropped():
    """A forged or corrupt timestamp (here 1-2 s ahead or behind, within the jump rule) does not
    move the clock or enter the rows; a real clock step is followed after CLOCK_CONFIRM samples."""
    a = MeasurementAssembler()
    for k in range(50):
        a.on_attitude(_att(5000 + 10 * k), 0.001 * (10 * k) + 0.001)
    now = 0.001 * 490 + 0.001
    before = a.ap_now_ms(now)
    a.on_attitude(_att(5490 + 1500), now)  # 1.5 s in the future
    a.on_attitude(_att(5490 - 1200), now)  # 1.2 s in the past
    assert a.counters["clock_outliers"] == 2 and a.ap_now_ms(now) == pytest.approx(before)
    assert max(a.rows) <= 5490
    # the autopilot's clock steps by +10 s: followed after CLOCK_CONFIRM agreeing samples
    for k in range(a.CLOCK_CONFIRM):
        a.on_attitude(_att(15500 + 10 * k), now + 0.010 * (k + 1))
    assert a.counters["clock_reanchored"] == 1
    assert a.ap_now_ms(now + 0.010 * a.CLOCK_CONFIRM) == pytest.approx(15500 + 10 * (a.CLOCK_CONFIRM - 1), abs=1)


def _slowing_clock(a: MeasurementAssembler, seconds: float = 25.0) -> list[float]:
    """100 Hz attitudes from an autopilot whose clock's rate against the wall falls from 0.98 to
    0.88 in 20 s (PX4 SITL with SIH on a loaded CI host), 1-15 ms on the way; returns the newest
    sample's age at its arrival once 4 s have passed."""
    rng = np.random.default_rng(3)
    wall, ages, k = 0.0, [], 0
    while wall < seconds:
        rate = max(0.88, 0.98 - 0.005 * wall)
        wall += 0.010 / rate
        t_ms = 5000 + 10 * k
        rx = wall + rng.uniform(0.001, 0.015)
        a.on_attitude(_att(t_ms), rx)
        if wall > 4.0 and a.att is not None and a.att.time_boot_ms == t_ms:
            ages.append(a.ap_now_ms(rx) - t_ms)
        k += 1
    return ages


def test_clock_follows_an_autopilot_that_slows_to_088_of_the_wall():
    """With the SITL configs' clock_rate_tolerance (0.25) the estimate follows a clock that slows
    to 0.88 of the wall: the newest sample's age at its arrival stays the link's delay and no
    sample is dropped. With a real autopilot's tolerance (0.05, the default, as every config had)
    the same clock ages by the rest of its drift, 70 ms per s, until its samples are dropped as
    too old: what made the loaded CI host's flights go stale at their takeoff."""
    from companion.base.config import load

    a = MeasurementAssembler()
    a.max_skew = load("companion", "configs/companion_px4_sih.yaml").telemetry.clock_rate_tolerance
    ages = _slowing_clock(a)
    assert a.counters["clock_outliers"] == 0, dict(a.counters)
    assert max(ages) < 40.0, f"largest age at arrival {max(ages):.0f} ms"
    assert a.clock_rate == pytest.approx(0.88, abs=0.01)
    strict = MeasurementAssembler()
    assert strict.max_skew == load("companion").telemetry.clock_rate_tolerance == 0.05
    ages = _slowing_clock(strict)
    assert strict.counters["clock_outliers"] > 0 and max(ages) > 300.0, (max(ages), dict(strict.counters))


def test_a_growing_link_delay_is_not_taken_for_a_slow_clock():
    """A queue filling on a real autopilot's link (each sample 100 ms later than the one 1 s
    before): with the default tolerance the estimate does not take it for a clock at 0.9 of the
    wall, so the samples age past the stale threshold (0.1 s) within seconds."""
    a = MeasurementAssembler()
    for k in range(800):  # 8 s; the delay grows 0.1 s per second from the third
        t_ms = 5000 + 10 * k
        a.on_attitude(_att(t_ms), 0.010 * k + 0.002 + max(0.0, 0.1 * (0.010 * k - 2.0)))
    now = 0.010 * 799 + 0.002 + 0.1 * (7.99 - 2.0)
    assert a.ap_now_ms(now) - 5000 - 10 * 799 > 200.0


def test_lockstep_clock_is_not_checked_against_the_wall():
    """In lockstep the autopilot clock runs at whatever pace the steps go (here half the wall's):
    with the check off (the runner's setting for lockstep) no sample is dropped; a real-time
    check would drop them once the drift passes CLOCK_LATE_MS."""
    for check, dropped in ((False, 0), (True, 1)):
        a = MeasurementAssembler()
        a.clock_check = check
        for k in range(200):  # 2 s of autopilot time over 4 s of wall
            a.on_attitude(_att(1000 + 10 * k), 0.020 * k)
        assert (a.counters["clock_outliers"] > 0) == bool(dropped)


def test_recorder_rows_counters_and_summary(tmp_path):
    """The recorder's signals.csv row (a held step: no pipeline output), its deadline misses, its
    counters and the online mission RMSE in the summary, after the session's own figures."""
    from companion.app.logs import columns, read_events, read_log
    from companion.app.recorder import Recorder

    rec = Recorder(tmp_path, 6, 0.01, None, CompanionConfig().log)
    rec.count("ticks")
    rec.count("ticks")
    rec.count("heartbeats_mismatched")  # a counter first counted here joins the summary
    y, ref, u = np.arange(9.0), np.array([0.0, 1.0, 2.0, 3.0]), np.full(6, 2.5)
    rec.row(boot_ms=1234.0, t=0.5, phase="flying", code=3, y=y, out=None, u=u, ref=ref,
            tick_start=-1e9, rx=None, fallback=True)  # a step that began long ago: a deadline miss
    rec.mission_error(np.array([3.0, 0.0, 4.0]))
    rec.mission_error(np.array([0.0, 0.0, 0.0]))
    rec.events.write("takeoff", t=0.0)
    s = rec.summary({"end": "COMPLETED"}, {"late_rows": 0}, {"init_s": 1.0}, {"t_end": 9.0})
    rec.close()
    assert list(s)[:8] == ["end", "ticks", "timeout_ticks", "deadline_misses", "fallbacks", "setpoints",
                           "statustexts", "heartbeats_mismatched"]
    assert s["ticks"] == 2 and s["deadline_misses"] == 1 and s["deadline_miss_rate"] == 0.5
    assert list(s)[-7:] == ["late_rows", "health", "startup", "plan", "rmse_mission_m", "mission_rows",
                            "theta_hat_final"]
    assert s["rmse_mission_m"] == pytest.approx(math.sqrt(25.0 / 2)) and s["mission_rows"] == 2
    assert s["theta_hat_final"] is None and math.isnan(s["solve_ms"]["median"]) and s["plan"] == {"t_end": 9.0}
    a = read_log(tmp_path / "signals.csv")
    assert list(a) == columns(6) and len(a["t_s"]) == 1
    assert a["t_boot_ms"][0] == 1234 and a["phase"][0] == 3 and a["y_z"][0] == 8.0 and a["ref_z"][0] == 3.0
    assert np.isnan(a["xh_x"][0]) and a["status"][0] == -1 and a["deadline_miss"][0] == 1 and a["fallback"][0] == 1
    assert np.isnan(a["latency_ms"][0]) and a["u6"][0] == 2.5
    assert [e["event"] for e in read_events(tmp_path)] == ["takeoff"]


def test_estimator_overrides_hold_the_faults_for_good_with_rates():
    """On a rotor-level plant the live companion's estimator is offset-free with the faults held
    for the first second; with --output rates (the autopilot allocates) for good; none on paper."""
    from companion.app.session import FAULTS_HELD_S, estimator_overrides

    assert estimator_overrides("paper", "motors", 0.01) == {}
    motors = estimator_overrides("realistic", "motors", 0.01)
    rates = estimator_overrides("realistic", "rates", 0.01)
    assert motors["disturbance"]["enabled"] and motors["disturbance"]["fault_warmup_s"] == 1.0
    assert rates["disturbance"]["enabled"] and rates["disturbance"]["fault_warmup_s"] == FAULTS_HELD_S


def test_udpin_answers_the_autopilot_not_a_sender_posing_as_it(monkeypatch):
    """A ``udpin`` link answers the address the autopilot's messages come from. Another port that
    sends messages as system 1/1 (unsigned, anyone can) does not take the setpoints away while the
    autopilot speaks (counted ``other_peer``), nor keeps the link alive (``last_rx``, the
    link-lost failsafe's clock); it does once the autopilot was silent for PEER_SILENT_S (an
    autopilot restarted on a new port)."""
    import socket
    import time

    from companion.app.link import UdpInTransport
    from companion.base.net import free_udp_port

    monkeypatch.setattr(UdpInTransport, "PEER_SILENT_S", 0.3)
    port = free_udp_port()
    link = Link(f"udpin:127.0.0.1:{port}", sysid=1, compid=191)
    link.accept = (1, 1)
    ap, rogue = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    try:
        for s in (ap, rogue):
            s.bind(("127.0.0.1", 0))
            s.settimeout(0.2)
        mav = mavlink.MAVLink(None, 1, 1)

        def speak(s):
            s.sendto(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav), ("127.0.0.1", port))
            assert link.poll(1.0) == 1

        def who_hears() -> list:
            link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))
            heard = []
            for name, s in (("autopilot", ap), ("rogue", rogue)):
                try:
                    s.recv(512)
                    heard.append(name)
                except socket.timeout:
                    pass
            return heard

        speak(ap)
        assert who_hears() == ["autopilot"]
        for _ in range(3):
            speak(rogue)
            speak(ap)
            alive = link.last_rx
            speak(rogue)
            assert link.last_rx == alive  # the rogue does not keep the link alive
        assert who_hears() == ["autopilot"] and link.counters["other_peer"] == 6, dict(link.counters)
        time.sleep(0.35)  # the autopilot falls silent
        speak(rogue)
        assert who_hears() == ["rogue"]
    finally:
        ap.close()
        rogue.close()
        link.transport.close()


def test_fault_estimates_are_reported_from_the_start_ups_end():
    """In the start-up's identification (its burst moves healthy estimates by tenths) no motor fault
    and no clipped-estimate alert is reported; every other alert is. A fault still there at the
    start-up's end is reported then; the NAMED_VALUE_FLOATs carry the estimates throughout."""
    from types import SimpleNamespace

    from companion.app.reports import Reporter
    from companion.core.pipeline import Excitation

    excite = Excitation(load("controller").excitation, 6, 0.01)
    excite(0.0, np.zeros(6))  # the first excited step: the start-up runs from t = 0
    end = excite.cfg.startup_s
    assert end > 0 and excite.identifying(end - 0.01) and not excite.identifying(end)
    pipe = SimpleNamespace(excite=excite, isolations=[], rotor_losses=[], lost=np.zeros(6, bool))
    said, sent = [], []
    link = SimpleNamespace(named_value_float=lambda ms, name, v: sent.append((name, v)))
    rep = Reporter(link, lambda kind, text, **kw: said.append((kind, kw.get("motor"), kw.get("alert"))),
                   CompanionConfig(), 6)
    out = SimpleNamespace(theta_hat=np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0]), flags=np.zeros(9, bool),
                          alerts=("theta_out_of_range", "no_hover_margin"))
    rep.step(1000.0, out, np.zeros(9), pipe, t=1.0)
    assert said == [("controller_alert", None, "no_hover_margin")] and ("theta1", 0.3) in sent
    rep.step(1000.0 * (end + 1.0), out, np.zeros(9), pipe, t=end)
    assert ("motor_fault", 1, None) in said and ("controller_alert", None, "theta_out_of_range") in said
    assert len(said) == 3
