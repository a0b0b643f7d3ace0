"""The anomaly experiments' wiring: the experiment subcommands on small grids and short flights, the campaign
runner for sensor-faults, and the shipped trained detector."""
from __future__ import annotations

import json

import numpy as np
import pytest

from companion import cli
from companion.assemble import detector_for
from companion.base.config import load
from companion.core import anomaly as an
from companion.detector_files import default_detector_path, load_detector, open_detector
from companion.experiments import anomaly_exp as ex


def _run(argv) -> int:
    return cli.main(argv)


def test_esn_noise_cli_on_a_flight(tmp_path, capsys):
    out = tmp_path / "en"
    assert _run(["experiment", "esn-noise", "--out", str(out), "--levels", "0,0.3", "--repeats", "1",
                 "--duration", "10"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["kind"] == "esn-noise" and s["noise"] == [0.0, 0.3]
    assert s["signals_source"]["scenario"] == "lemniscate" and s["signals_source"]["samples"] == 1000
    assert s["signals_source"]["sensor_noise"]["angle_rad"] > 0
    for m in ("esn", "lpf"):
        for sig in ex.SIGNALS:
            v = s["nrmse"][m][sig]
            assert len(v) == 2 and v[0] < v[1]
    with np.load(out / "arrays.npz") as z:
        assert set(z.files) == set(ex.SIGNALS) and z["roll"].shape == (1000,)
    png = out / "fig5_esn_noise.png"
    assert png.stat().st_size > 1000
    png.unlink()
    assert _run(["plot", str(out)]) == 0 and png.exists()  # redrawn from the saved summary
    assert "esn_below_lpf_fraction" in capsys.readouterr().out


def test_anomaly_mcc_cli_on_a_flight(tmp_path):
    out = tmp_path / "am"
    assert _run(["experiment", "anomaly-mcc", "--out", str(out), "--periods", "20,50", "--betas", "2,8",
                 "--duration", "10"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["kind"] == "anomaly-mcc" and s["periods"] == [20, 50] and s["betas"] == [2.0, 8.0]
    assert np.array(s["mcc"]["esn"]["roll"]).shape == (2, 2)  # [i_beta][i_period]
    assert 0.0 <= s["esn_ge_lpf_fraction"] <= 1.0
    assert min(s["mcc"]["esn"][sig][1][1] for sig in ex.SIGNALS) > 0.9  # 8 sigma spikes are found
    assert (out / "fig6_anomaly_mcc.png").exists()


def test_sensor_faults_through_the_runner(tmp_path):
    """Two short flights (ESN gating, none) in two worker processes of the campaign runner."""
    out = tmp_path / "sf"
    assert _run(["experiment", "sensor-faults", "--out", str(out), "--trials", "1", "--duration", "12",
                 "--workers", "2", "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["kind"] == "sensor-faults" and s["methods"] == ["esn", "none"] and s["flights"] == 2
    for m in ("esn", "none"):
        assert {"rmse_xyz_m", "fault_mean_abs", "fault_settled_max_abs", "mcc"} <= set(s[m])
        assert s[m]["crashed"] == 0
    (esn,), (none,) = s["per_flight"]["esn"], s["per_flight"]["none"]
    assert esn["seed"] == none["seed"] and esn["spikes_per_channel"] == none["spikes_per_channel"]
    # gating finds the spikes (measured 0.91 on this 12 s flight with the current controller, whose
    # 0.2 N excitation moves the vehicle more; 0.963 over the 100 s sensor-fault experiment); no
    # gating flags none
    assert esn["mcc"] > 0.85 and none["mcc"] == 0.0
    assert s["esn"]["fault_mean_abs"] < s["none"]["fault_mean_abs"]
    with np.load(out / "arrays.npz") as z:
        assert z["theta_hat"].shape[:2] == (2, 1) and z["fault_mean_abs"].shape == (2, 1)
    for p in ("sensor_faults_estimates.png", "sensor_faults_errors.png"):
        (out / p).unlink()
    assert _run(["plot", str(out)]) == 0 and (out / "sensor_faults_errors.png").exists()


def test_make_detector_loads_the_shipped_file():
    path = default_detector_path("esn")
    assert path.exists() and path.stat().st_size < 200_000
    ref = load_detector(path)
    assert ref.predictor.n_trained > 10_000 and np.all(ref.spread0 > 0)
    for det in (open_detector("esn"), detector_for("esn")):
        np.testing.assert_array_equal(det.predictor.Wout, ref.predictor.Wout)
        np.testing.assert_array_equal(det.spread0, ref.spread0)
        assert det.cfg == load("anomaly")  # the file's network, today's detection settings
    lpf = detector_for("lpf")
    assert lpf.cfg.method == "lpf" and np.all(lpf.spread0 > 0)
    assert open_detector("esn", path=False).predictor.n_trained == 0  # explicitly untrained


def test_train_detector_cli(tmp_path):
    out = tmp_path / "det.npz"
    assert _run(["experiment", "train-detector", "--out", str(out), "--duration-scale", "0.05",
                 "--workers", "1", "--no-progress"]) == 0
    det = open_detector("esn", path=out)
    assert det.predictor.n_trained > 0 and np.all(det.spread0 > 0)
    with pytest.raises(an.AnomalyFileError, match="method='esn'"):
        open_detector("lpf", path=out)
