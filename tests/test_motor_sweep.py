"""The single-motor sweep: the max_tolerated rule on hand-made results, the grid's validation,
and a tiny grid through the real runner (summary structure, arrays, figures, redraw)."""
import json

import numpy as np
import pytest

from companion.experiments import campaigns, motor_sweep as ms


def _flight(rmse, final, crashed=False, tilt=3.0):
    return {"summary": {"rmse_xyz_m": rmse, "final_error_m": final, "crashed": crashed, "max_tilt_deg": tilt}}


def test_max_tolerated_rule():
    lv = [0.0, 0.1, 0.2, 0.3]
    ok = np.array([[1, 1], [1, 1], [1, 0], [1, 1]], bool)
    assert campaigns.max_tolerated(lv, ok) == 0.1  # one failed trial at 0.2 ends it; 0.3 passing does not count
    assert campaigns.max_tolerated(lv, np.ones((4, 2), bool)) == 0.3
    assert campaigns.max_tolerated(lv, np.array([[0, 1], [1, 1], [1, 1], [1, 1]], bool)) is None
    # the order the levels are given in does not matter
    assert campaigns.max_tolerated([0.2, 0.0, 0.1], np.array([[0], [1], [1]], bool)) == 0.1
    with pytest.raises(ValueError, match="levels x trials"):
        campaigns.max_tolerated(lv, np.ones((3, 2), bool))
    # recovered: never flipped and the last-5-s error at most 0.5 m; a NaN error is a failure
    rec = campaigns.recovered([False, True, False, False], [0.5, 0.01, 0.51, np.nan])
    assert rec.tolist() == [True, False, False, False]


def test_summary_from_hand_made_flights():
    controllers, estimators = ["nmpc", "px4-cascade"], ["aekf"]
    groups, levels, trials = [(1,), (2,), (1, 2)], [0.0, 0.1, 0.2], 2
    specs = ms.make_specs(controllers, estimators, groups, levels, trials, "motor_sweep_hover", None, "esn", None)
    assert len(specs) == 2 * 1 * 3 * 3 * 2
    s0 = next(s for s in specs if s["group"] == "1+2" and s["level"] == 0.2)
    assert s0["theta"] == [0.2, 0.2, 0, 0, 0, 0] and s0["anomaly"] == "esn"

    def outcome(spec):
        c, g, lv, tr = spec["controller_kind"], spec["group"], spec["level"], spec["seed"] - ms.SEED0
        if c == "nmpc" and g == "1" and lv == 0.1 and tr == 1:
            return _flight(5.0, 0.05, crashed=True)  # flipped (and back): not tolerated at 0.1
        if c == "nmpc" and g == "2" and lv == 0.2:
            return _flight(0.9, 0.8)  # did not get back within 0.5 m
        if c == "px4-cascade" and g == "1+2" and lv == 0.0 and tr == 0:
            return _flight(0.4, 0.6)  # already fails at zero
        return _flight(0.1 + lv, 0.02 + lv / 10)

    results = [outcome(s) for s in specs]
    arrays = ms.collect(specs, results, controllers, estimators, groups, levels, trials)
    assert arrays["rmse"].shape == (2, 1, 3, 3, 2)
    res = ms.summarize(arrays, controllers, estimators, groups, levels)
    assert res["nmpc"]["aekf"]["1"]["max_tolerated"] == 0.0
    assert res["nmpc"]["aekf"]["2"]["max_tolerated"] == 0.1
    assert res["nmpc"]["aekf"]["1+2"]["max_tolerated"] == 0.2
    assert res["px4-cascade"]["aekf"]["1"]["max_tolerated"] == 0.2
    assert res["px4-cascade"]["aekf"]["1+2"]["max_tolerated"] is None
    r = res["nmpc"]["aekf"]["1"]
    assert r["flipped_trials"] == [0, 1, 0] and r["recovered_trials"] == [2, 1, 2]
    np.testing.assert_allclose(r["rmse_mean"], [0.1, (0.2 + 5.0) / 2, 0.3])
    with pytest.raises(ValueError, match="no result"):
        ms.collect(specs[:-1], results[:-1], controllers, estimators, groups, levels, trials)


@pytest.mark.parametrize("kw, msg", [
    ({"motors": [7]}, "motor 7 is out of range"),
    ({"motors": [0]}, "motor 0 is out of range"),
    ({"motors": []}, "at least one motor"),
    ({"levels": [0.0, 1.2]}, "level 1.2 is outside"),
    ({"levels": [-0.1]}, "outside"),
    ({"levels": [float("nan")]}, "outside"),
    ({"trials": 0}, "at least one trial"),
    ({"controllers": ["lqr"]}, "unknown controller 'lqr'"),
    ({"estimators": ["ukf"]}, "unknown estimator 'ukf'"),
    ({"reference": "circle"}, "unknown reference 'circle'"),
])
def test_bad_grid_is_refused_before_flying(tmp_path, kw, msg):
    args = dict(motors=[1], levels=[0.0], trials=1, progress=False)
    args.update(kw)
    with pytest.raises(ValueError, match=msg):
        ms.motor_sweep(tmp_path / "x", **args)
    assert not (tmp_path / "x").exists()


def test_cli_reports_a_bad_motor(capsys, tmp_path):
    from companion.cli import main

    assert main(["experiment", "motor-sweep", "--out", str(tmp_path / "x"), "--motors", "1,9"]) == 2
    assert "motor 9 is out of range" in capsys.readouterr().err


def test_tiny_grid_end_to_end(tmp_path):
    out = tmp_path / "ms"
    s = ms.motor_sweep(out, motors=[1], levels=[0.0, 0.6], trials=1, controllers=["px4-cascade", "nmpc"],
                       estimators=["truth"], duration_s=7.0, workers=2, progress=False)
    saved = json.loads((out / "summary.json").read_text())
    assert saved["kind"] == "motor-sweep" and saved["groups"] == ["1"] and saved["levels"] == [0.0, 0.6]
    for c in ("px4-cascade", "nmpc"):
        r = saved["results"][c]["truth"]["1"]
        assert set(r) >= {"max_tolerated", "rmse_mean", "flipped_trials", "recovered_trials", "final_error_mean"}
        assert len(r["rmse_mean"]) == 2 and all(v is not None and v > 0 for v in r["rmse_mean"])
    z = np.load(out / "arrays.npz")
    assert z["rmse"].shape == (2, 1, 1, 2, 1)
    # the summary's max_tolerated is the rule applied to the saved arrays
    ok = campaigns.recovered(z["flipped"], z["final_error"])
    for ci, c in enumerate(["px4-cascade", "nmpc"]):
        assert s["results"][c]["truth"]["1"]["max_tolerated"] == campaigns.max_tolerated([0.0, 0.6], ok[ci, 0, 0])
    # with the true state (and, for the NMPC, the true fault) both fly 0.6 on one motor
    assert s["results"]["px4-cascade"]["truth"]["1"]["max_tolerated"] == 0.6
    rec = json.loads((out / "config.json").read_text())
    assert rec["cascade"]["rate"]["mc_rollrate_p"] > 0 and rec["motors"] == [1]
    from companion.experiments.figures import redraw

    names = sorted(p.name for p in redraw(out))
    assert names == ["motor_sweep_heatmap.png", "motor_sweep_rmse.png"]


def test_local_and_dask_give_the_same_sweep(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    kw = dict(motors=[2], pairs=False, levels=[0.0, 0.5], trials=2, controllers=["px4-cascade"],
              estimators=["aekf"], duration_s=6.0, progress=False)
    local = ms.motor_sweep(tmp_path / "local", workers=2, **kw)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        dask = ms.motor_sweep(tmp_path / "dask", scheduler=cluster.scheduler_address, **kw)
    assert local["results"] == dask["results"]
    assert local["results"]["px4-cascade"]["aekf"]["2"]["max_tolerated"] == 0.5
