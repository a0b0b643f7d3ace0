"""Estimation in the closed loop, and the campaigns through the real runner (local and Dask)."""
import json

import numpy as np
import pytest

from companion.base.config import ExcitationConfig, load
from companion.experiments import campaigns
from companion.experiments.flight import fly
from sim_bridge.physics import FaultSchedule


def test_aekf_closed_loop_learns_a_constant_fault():
    scn = load("scenario", "fault_sweep").model_copy(update={"duration_s": 15.0})
    res = fly(scn, load("controller", "default"), estimator="aekf", seed=1,
              faults=FaultSchedule.constant(0.3, 6, 5.0))
    a = res.arrays
    assert not res.summary["crashed"]
    late = a["t"] > 12.0
    # the collective loss is what the vehicle's motion reveals first and best
    assert abs(a["theta_hat"][late].mean() - 0.3) < 0.03
    assert res.summary["final_error_m"] < 0.5


def test_ekf_and_aekf_agree_without_fault():
    scn = load("scenario", "fault_sweep").model_copy(update={"duration_s": 8.0, "actuator_faults": []})
    # same controller for both, without the fault-triggered excitation (the EKF never triggers it)
    ctrl = load("controller", "default").model_copy(update={"excitation": ExcitationConfig()})
    e = fly(scn, ctrl, estimator="ekf", seed=3, faults=FaultSchedule(None, 6))
    a = fly(scn, ctrl, estimator="aekf", seed=3, faults=FaultSchedule(None, 6))
    assert abs(e.summary["rmse_xyz_m"] - a.summary["rmse_xyz_m"]) < 0.05
    assert np.max(np.abs(e.arrays["x_hat"][:, [6, 8, 10]] - a.arrays["x_hat"][:, [6, 8, 10]])) < 0.1
    # unidentifiable directions (paired opposite motors) let single estimates wander a little;
    # the first half second is the filter's own start-up (velocities unknown at take-over)
    th = a.arrays["theta_hat"][a.arrays["t"] >= 0.5]
    assert np.max(th) < 0.15 and np.mean(th) < 0.03, (np.max(th, axis=0), np.mean(th))


def _small_sweep(tmp, **kw):
    return campaigns.fault_sweep(tmp, levels=[0.0, 0.3], trials=1, estimators=("ekf", "aekf"),
                                 duration_s=10.0, progress=False, **kw)


def test_reduced_sweep_local_and_dask_identical(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    local = _small_sweep(tmp_path / "local", workers=2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        dask = _small_sweep(tmp_path / "dask", scheduler=cluster.scheduler_address)
    for e in ("ekf", "aekf"):
        assert local[e]["rmse_mean"] == dask[e]["rmse_mean"]
        assert local[e]["max_tolerated"] == dask[e]["max_tolerated"]
    assert local["aekf"]["max_tolerated"] == 0.3
    saved = json.loads((tmp_path / "local" / "summary.json").read_text())
    assert saved["levels"] == [0.0, 0.3]
    assert (tmp_path / "local" / "fig3_rmse.png").exists()
    rec = json.loads((tmp_path / "local" / "config.json").read_text())
    assert rec["controller"]["horizon_np"] == 100 and set(rec["estimators"]) == {"ekf", "aekf"}
    z = np.load(tmp_path / "local" / "arrays.npz")
    assert z["rmse"].shape == (2, 2, 1)


def test_short_asymmetric_run(tmp_path):
    s = campaigns.asymmetric(tmp_path, trials=2, duration_s=20.0, workers=2, progress=False)
    assert s["crashed_trials"] == 0
    assert len(s["convergence_s"]) == 1 and len(s["convergence_s"][0]) == 6  # one change before 20 s
    assert (tmp_path / "fig4_fault_estimates.png").exists()
    from companion.experiments.figures import redraw
    assert redraw(tmp_path)[0].name == "fig4_fault_estimates.png"


def test_convergence_rule():
    t = np.arange(0, 10, 0.5)
    truth = np.zeros((t.size, 1))
    truth[t >= 2] = 0.1
    est = truth.copy()
    est[(t >= 2) & (t < 3.5)] = 0.0  # wrong until 3.5 s
    est[t >= 9.5] = 0.5  # diverges at the end -> never settled for a second change
    assert campaigns.convergence(t, est, truth, [2.0]) == [[None]]
    est[t >= 9.5] = 0.1
    assert campaigns.convergence(t, est, truth, [2.0]) == [[1.5]]


def test_every_result_kind_has_its_registered_figures(tmp_path, capsys):
    """companion plot DIR finds the drawer of every kind an experiment writes, and refuses a kind
    nobody draws (or a path that is no result directory) with a message that names it."""
    from companion import cli
    from companion.experiments import figures

    assert set(figures.kinds()) == {"flight", "fault-sweep", "asymmetric", "motor-sweep", "rotor-loss",
                                    "esn-noise", "anomaly-mcc", "sensor-faults", "esn-real"}
    (tmp_path / "summary.json").write_text(json.dumps({"kind": "no-such-kind"}))
    with pytest.raises(ValueError, match="no-such-kind"):
        figures.redraw(tmp_path)
    assert cli.main(["plot", str(tmp_path)]) == 2
    assert "no figures for result kind 'no-such-kind'" in capsys.readouterr().err
    assert cli.main(["plot", str(tmp_path / "absent")]) == 2
    with pytest.raises(ValueError, match="drawn by .*plot_fault_sweep already"):
        figures.register("fault-sweep")(lambda d: [])


def _same_flight(a: dict, b: dict) -> bool:
    """Two flight_task results equal but for the wall-clock figures."""
    wall = ("wall_s", "solve_ms")
    sa = {k: v for k, v in a["summary"].items() if k not in wall}
    sb = {k: v for k, v in b["summary"].items() if k not in wall}
    return sa == sb and a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a if k != "summary")


@pytest.mark.parametrize("plant", ["paper", "realistic"])
def test_flights_sharing_the_time_before_their_fault_fly_as_they_do_alone(plant):
    """run_flights flies the part before the fault once for the flights that differ only in their
    fault, then each from a copy: every flight must be the one it is alone, bit for bit (levels and
    per-motor faults, a flight that loses the vehicle, an array kept), in the specs' order."""
    base = {"scenario": "fault_sweep", "controller": None, "duration_s": 6.5, "plant": plant, "t_fault": 5.0}
    specs = [dict(base, estimator="aekf", seed=1000, level=lv) for lv in (0.0, 0.3, 0.9)]
    specs += [dict(base, estimator="aekf", seed=1000, theta=[0.0, 0.0, 0.4, 0.0, 0.0, 0.0], group="3"),
              dict(base, estimator="ekf", seed=1001, level=0.2, stride=5, keep=("x", "ref"))]
    shared = campaigns.run_flights(specs, workers=1, progress=False, per_task=2)
    alone = [campaigns.flight_task(s) for s in specs]
    assert len(shared) == len(specs)
    for s, a, b in zip(specs, shared, alone):
        assert _same_flight(a, b), (s, a["summary"], b["summary"])
    assert "x" in shared[-1] and shared[-1]["x"].shape == alone[-1]["x"].shape
