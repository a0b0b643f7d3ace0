"""Experiment functions of III-C / III-D (companion.experiments.anomaly_exp) on small grids."""
from __future__ import annotations

import json

import numpy as np
import pytest

from companion.experiments import anomaly_exp as ex


@pytest.fixture(scope="module")
def sig():
    return ex.dev_signals(duration_s=40.0, seed=1)


def test_dev_signals_are_consistent():
    s = ex.dev_signals(duration_s=60.0, noise=(0.0, 0.0, 0.0))
    assert set(s) == set(ex.SIGNALS) and all(len(v) == 6000 for v in s.values())
    # roll rate is the derivative of roll; roll a few degrees; y the lemniscate's lateral axis
    np.testing.assert_allclose(np.gradient(s["roll"], 0.01)[5:-5], s["roll_rate"][5:-5], atol=2e-3)
    assert 0.02 < np.max(np.abs(s["roll"])) < 0.2 and np.max(np.abs(s["y"])) == pytest.approx(2.5, abs=1e-3)


def test_esn_noise_schema_and_trend(sig):
    r = ex.esn_noise(sig, noise_levels=[0.0, 0.2, 0.5], repeats=2, seed=0)
    assert r["noise"] == [0.0, 0.2, 0.5]
    for key in ("nrmse", "nrmse_noisy_target"):
        assert set(r[key]) == {"esn", "lpf"}
        for m in ("esn", "lpf"):
            assert set(r[key][m]) == set(ex.SIGNALS)
            for s in ex.SIGNALS:
                v = r[key][m][s]
                assert len(v) == 3 and np.all(np.isfinite(v)) and v[0] < v[1] < v[2]
    # the paper's Fig. 5 shape on roll and y
    for s in ("roll", "y"):
        assert np.all(np.array(r["nrmse"]["esn"][s]) < np.array(r["nrmse"]["lpf"][s]))
    json.dumps(r)  # JSON-ready


def test_esn_noise_is_seeded(sig):
    a = ex.esn_noise(sig, noise_levels=[0.1], repeats=1, seed=3)
    b = ex.esn_noise(sig, noise_levels=[0.1], repeats=1, seed=3)
    assert a["nrmse"] == b["nrmse"]


def test_anomaly_mcc_schema_nesting_and_plots(sig, tmp_path):
    r = ex.anomaly_mcc(sig, periods=[10, 50], betas=[1, 4, 8], seed=0)
    assert r["periods"] == [10, 50] and r["betas"] == [1.0, 4.0, 8.0]
    assert r["protocol"]["nesting"] == "mcc[method][signal][i_beta][i_period]"
    for m in ("esn", "lpf"):
        for s in ex.SIGNALS:
            M = np.array(r["mcc"][m][s])
            assert M.shape == (3, 2) and np.all((M >= -1) & (M <= 1))
            c = r["confusion"][m][s][0][1]  # beta 1, period 50
            assert c["tp"] + c["fn"] == len(range(300 + 25, 2000, 50))
    # large spikes are found by both detectors
    for m in ("esn", "lpf"):
        assert r["mcc"][m]["y"][2][1] > 0.95
    assert 0.0 <= ex.fraction_esn_ge_lpf(r) <= 1.0
    p = ex.save_json(r, tmp_path / "summary.json")
    png = ex.plot_mcc(p, tmp_path / "fig6.png")
    assert png.stat().st_size > 10_000
    assert ex.redraw("anomaly-mcc", tmp_path)[0].name == "fig6_anomaly_mcc.png"
    with pytest.raises(ValueError, match="no anomaly figure"):
        ex.redraw("fault-sweep", tmp_path)
    n = ex.esn_noise(sig, noise_levels=[0.0, 0.1], repeats=1)
    png5 = ex.plot_noise(ex.save_json(n, tmp_path / "noise.json"), tmp_path / "fig5.png")
    assert png5.stat().st_size > 10_000


def test_bad_signals_raise(sig):
    with pytest.raises(ValueError, match="missing"):
        ex.esn_noise({"roll": sig["roll"]})
    with pytest.raises(ValueError, match="same length"):
        ex.anomaly_mcc({**sig, "y": sig["y"][:-1]})
    with pytest.raises(ValueError, match="too few"):
        ex.esn_noise({k: v[:150] for k, v in sig.items()})


def test_esn_noise_follows_the_detectors_adaptation_setting(sig):
    """Default: the configured online RLS (as in flight); ``adapt=False`` freezes the readout and
    gives a different prediction under noise; the moving average is unaffected."""
    from companion.core.anomaly import AnomalyConfig

    d = ex.esn_noise(sig, noise_levels=[0.3], repeats=1, seed=2)
    on = ex.esn_noise(sig, noise_levels=[0.3], repeats=1, seed=2, cfg=AnomalyConfig(adapt=True))
    off = ex.esn_noise(sig, noise_levels=[0.3], repeats=1, seed=2, adapt=False)
    assert d["protocol"]["adapt"] is True and off["protocol"]["adapt"] is False
    assert d["nrmse"] == on["nrmse"]
    assert off["nrmse"]["esn"]["roll_rate"] != d["nrmse"]["esn"]["roll_rate"]
    assert off["nrmse"]["lpf"] == d["nrmse"]["lpf"]
