"""The ULog source (companion.sources.ulog): frame conversions, the 100 Hz grid, gaps, errors,
and ``companion experiment esn-real`` end to end, on the trimmed log in tests/data/ulog/."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from companion import cli
from companion.core.frames import euler_to_body_rates, euler_to_quaternion
from companion.sources import ulog as ul

LOG = Path(__file__).parent / "data" / "ulog" / "sample_12s.ulg"


def _rename(dst, topic, new_topic=None, fields=None):
    """A copy of the trimmed log with ``topic`` renamed and some of its fields renamed (base names)."""
    import copy

    from pyulog import ULog

    fields = fields or {}
    u = ULog(str(LOG))
    new = new_topic or topic
    fmt = copy.deepcopy(u.message_formats.pop(topic))
    fmt.name = new
    fmt.fields = [(t, n, fields.get(f, f)) for t, n, f in fmt.fields]
    u.message_formats[new] = fmt

    def ren(key):
        base, br, rest = key.partition("[")
        return fields.get(base, base) + br + rest

    for d in u.data_list:
        if d.name == topic:
            d.name = new
            for fd in d.field_data:
                fd.field_name = ren(fd.field_name)
            d.data = {ren(k): v for k, v in d.data.items()}
    u.write_ulog(str(dst))
    return dst


def test_quaternion_to_core_angles_known_answer():
    q = euler_to_quaternion(0.3, 0.2, 1.0)  # PX4 roll, pitch, yaw (FRD relative to NED)
    a = ul.attitude_to_core(q[None, :])[0]
    assert a == pytest.approx([0.3, -0.2, -1.0], abs=1e-12)  # core z-up: phi, -pitch, -yaw


def test_yaw_is_unwrapped_across_pi():
    yaws = np.linspace(3.0, 3.4, 9)  # crosses +pi
    q = np.array([euler_to_quaternion(0.0, 0.0, y) for y in yaws])
    psi = ul.attitude_to_core(q)[:, 2]
    assert np.all(np.abs(np.diff(psi)) < 0.1), psi
    assert psi == pytest.approx(-yaws, abs=1e-9)


def test_body_rates_to_core_euler_rates_known_answer():
    # level: FRD (p, q, r) -> core Euler rates (p, -q, -r)
    out = ul.rates_to_core(np.array([0.0]), np.array([[0.1, 0.2, 0.3]]), np.array([0.0]), np.zeros((1, 3)))[0]
    assert out == pytest.approx([0.1, -0.2, -0.3], abs=1e-12)
    # tilted: Euler rates -> FLU body rates -> FRD, and back through the source
    phi, theta, rates = 0.4, -0.3, (0.2, -0.5, 0.7)
    p, q, r = euler_to_body_rates(phi, theta, *rates)
    att = np.array([[phi, theta, 0.0], [9.0, 9.0, 0.0]])  # the second sample comes after the rate sample
    out = ul.rates_to_core(np.array([0.005]), np.array([[p, -q, -r]]), np.array([0.0, 0.01]), att)[0]
    assert out == pytest.approx(rates, abs=1e-12)


def test_samples_placed_in_the_slot_of_their_own_time():
    t = np.array([0.0, 0.004, 0.012, 0.031, 0.5])
    v = np.arange(5.0)[:, None]
    g, lost = ul.place_on_grid(t, v, 5, 0.01)
    assert lost == 1  # 0.0 and 0.004 share slot 0: the newest wins
    assert g[0, 0] == 1.0 and g[1, 0] == 2.0 and math.isnan(g[2, 0]) and g[3, 0] == 3.0 and math.isnan(g[4, 0])


def test_gaps_beyond_the_nominal_interval():
    nominal, gaps = ul.find_gaps(np.array([0.0, 0.1, 0.2, 0.5, 0.6, 0.7]))
    assert nominal == pytest.approx(0.1)
    assert len(gaps) == 1 and gaps[0] == pytest.approx((0.2, 0.3))


def test_trimmed_log_on_the_grid():
    log = ul.load(LOG, motors=True)
    assert log.rate_source == "sensor_combined"  # this PX4 version logs no vehicle_angular_velocity
    assert 11.0 < log.duration_s < 12.5 and log.y.shape == (len(log.t), 9)
    fresh = log.fresh
    assert 0.08 < fresh[:, 6].mean() < 0.12, fresh[:, 6].mean()  # 10 Hz position in a 100 Hz grid
    assert 0.8 < fresh[:, 0].mean() < 0.95, fresh[:, 0].mean()  # ~94 Hz attitude
    assert np.array_equal(fresh[:, 0], fresh[:, 4]) and np.array_equal(fresh[:, 6], fresh[:, 8])
    # the first attitude sample of the grid, computed from pyulog directly
    from pyulog import ULog

    a = ULog(str(LOG), ["vehicle_attitude"]).get_dataset("vehicle_attitude").data
    slots = np.rint((a["timestamp"].astype(np.int64) - log.t0_us) / 1e4).astype(int)
    k = next(i for i in range(len(slots) - 1) if slots[i] >= 0 and slots[i + 1] != slots[i])  # owns its slot
    q = [a[f"q[{i}]"][k] for i in range(4)]
    slot = slots[k]
    assert log.y[slot, [0, 2]] == pytest.approx(ul.attitude_to_core(np.array([q]))[0, :2], abs=1e-9)
    s = log.gap_summary()
    for name in ("attitude", "rates", "position"):
        assert s[name]["samples"] > 0 and s[name]["nominal_interval_ms"] > 0
    assert 95 < s["position"]["nominal_interval_ms"] < 105
    assert s["empty_slots_fraction"]["y"] > 0.85
    assert log.motors is not None and log.motors.values.shape[1] >= 4
    assert log.params["SYS_AUTOSTART"] == 10020


def test_rates_from_vehicle_angular_velocity_when_logged(tmp_path):
    # newer PX4 logs carry the filtered body rates in vehicle_angular_velocity.xyz: preferred
    p = _rename(tmp_path / "av.ulg", "sensor_combined", "vehicle_angular_velocity", {"gyro_rad": "xyz"})
    log, ref = ul.load(p), ul.load(LOG)
    assert log.rate_source == "vehicle_angular_velocity" and ref.rate_source == "sensor_combined"
    assert np.allclose(log.y, ref.y, equal_nan=True)


def test_missing_field_is_named(tmp_path):
    p = _rename(tmp_path / "nz.ulg", "vehicle_local_position", fields={"z": "z_other"})
    with pytest.raises(ul.ULogError, match="topic 'vehicle_local_position' has no field 'z'"):
        ul.load(p)


def test_missing_file(tmp_path):
    with pytest.raises(ul.ULogError, match="no such file"):
        ul.load(tmp_path / "nope.ulg")


def test_corrupt_bytes(tmp_path):
    p = tmp_path / "bad.ulg"
    p.write_bytes(np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    with pytest.raises(ul.ULogError, match="not a readable ULog") as e:
        ul.load(p)
    assert "bad.ulg" in str(e.value)


def test_missing_topic_is_named(tmp_path):
    p = ul.trim(LOG, tmp_path / "nopos.ulg", 0.0, 12.0, topics=("vehicle_attitude", "sensor_combined"))
    with pytest.raises(ul.ULogError, match="'vehicle_local_position' is not in the log"):
        ul.load(p)
    p = ul.trim(LOG, tmp_path / "norates.ulg", 0.0, 12.0, topics=("vehicle_attitude", "vehicle_local_position"))
    with pytest.raises(ul.ULogError, match="no body rates"):
        ul.load(p)
    p = ul.trim(LOG, tmp_path / "nomot.ulg", 0.0, 12.0, topics=ul.TOPICS[:-1])
    with pytest.raises(ul.ULogError, match="'actuator_outputs' is not in the log"):
        ul.load(p, motors=True)


def test_too_short_says_how_long(tmp_path):
    p = ul.trim(LOG, tmp_path / "short.ulg", 0.0, 1.5)
    with pytest.raises(ul.ULogError, match=r"overlap for 1\.\d+ s .*at least 10\.00 s"):
        ul.load(p, min_duration_s=10.0)
    assert cli.main(["experiment", "esn-real", "--ulog", str(p), "--out", str(tmp_path / "o")]) == 2


def test_esn_real_end_to_end(tmp_path, capsys):
    out = tmp_path / "er"
    rc = cli.main(["experiment", "esn-real", "--ulog", str(LOG), "--out", str(out), "--levels", "0,0.2",
                   "--trials", "1", "--periods", "50,100", "--betas", "3,8", "--estimator"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["kind"] == "esn-real" and s["source"]["rate_source"] == "sensor_combined"
    for m in ("esn", "lpf"):
        for sig in ("roll", "roll_rate"):
            v = s["fig5"]["nrmse"][m][sig]
            assert len(v) == 2 and np.all(np.isfinite(v)) and v[0] < v[1], (m, sig, v)
    assert np.array(s["fig6"]["mcc"]["esn"]["roll"]).shape == (2, 2)
    assert s["fig6"]["protocol"]["n_scored"]["y"] < 0.15 * s["fig6"]["protocol"]["n_scored"]["roll"]
    assert set(s["false_alarms"]) == {"phi", "phid", "theta", "thetad", "psi", "psid", "x", "y", "z"}
    assert all(v["scored"] > 0 for v in s["false_alarms"].values())
    # the trimmed log's motors sit at PWM_DISARMED: the estimator run says it cannot judge
    assert s["estimator"]["pwm_range"] == [900.0, 900.0] and "cannot be judged" in s["estimator"]["finding"]
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["trials"] == 1 and cfg["ulog"].endswith("sample_12s.ulg")
    with np.load(out / "arrays.npz") as z:
        assert z["y"].shape[1] == 9 and z["est_theta"].shape[1] == 4
    pngs = ["fig5_esn_noise_real.png", "fig6_anomaly_mcc_real.png", "real_signals_flags.png", "aekf_real.png"]
    for name in pngs:
        (out / name).unlink()
    assert cli.main(["plot", str(out)]) == 0
    assert all((out / n).stat().st_size > 1000 for n in pngs)
    assert "targets" in capsys.readouterr().out


def test_zero_order_hold_and_spikes_on_fresh_samples():
    from companion.experiments.anomaly_exp import _snap_to_fresh

    Y = np.arange(6.0)[:, None] * np.ones((1, 2))
    F = np.ones((6, 2), dtype=bool)
    F[[0, 2, 3], 1] = False
    H = ul.zero_order_hold(Y, F)
    assert H[:, 0].tolist() == Y[:, 0].tolist()
    assert H[:, 1].tolist() == [1.0, 1.0, 1.0, 1.0, 4.0, 5.0]  # leading slot: the first fresh sample
    truth = np.zeros(6, dtype=bool)
    truth[[2, 5]] = True
    assert np.flatnonzero(_snap_to_fresh(truth, F[:, 1])).tolist() == [4, 5]


def test_fresh_masks_score_only_fresh_samples():
    from companion.experiments import anomaly_exp as ax

    rng = np.random.default_rng(0)
    n = 1600
    t = np.arange(n) * 0.01
    fresh_y = np.zeros(n, dtype=bool)
    fresh_y[::10] = True  # a 10 Hz channel
    y = np.sin(0.5 * t)
    y_held = ul.zero_order_hold(y[:, None], fresh_y[:, None])[:, 0]
    sig = {"roll": 0.05 * np.sin(t) + rng.normal(0, 1e-3, n), "roll_rate": 0.05 * np.cos(t), "y": y_held}
    r = ax.esn_noise(sig, noise_levels=[0.0], repeats=1, fresh={"y": fresh_y})
    assert r["protocol"]["n_scored"] == {"roll": 500, "roll_rate": 500, "y": 50}
    m = ax.anomaly_mcc(sig, periods=[50], betas=[5.0], fresh={"y": fresh_y})
    assert m["protocol"]["n_scored"]["y"] == 50 and np.isfinite(m["mcc"]["esn"]["y"][0][0])
    with pytest.raises(ValueError, match="fresh mask of 'y' has shape"):
        ax.esn_noise(sig, noise_levels=[0.0], repeats=1, fresh={"y": fresh_y[:-1]})
