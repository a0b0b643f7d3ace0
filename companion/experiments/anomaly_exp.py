"""Experiments III-C (ESN vs moving average under white noise, Fig. 5) and III-D (spike detection
MCC heatmaps, Fig. 6) as pure functions, plus plotting from saved results.

Inputs are measured signals as a dict ``name -> 1-D array`` with the keys ``roll`` (phi, rad),
``roll_rate`` (phid, rad/s) and ``y`` (m), all sampled at the same rate (the paper's dt = 0.01 s).
They are the inputs of the first ESN group (phi, phid, y); the other six channels are held at 0.

Protocol (ours, the paper gives no split)
    The first ``train_frac`` (default 0.5) of every signal is clean training data: the ESN readout
    is RLS-trained on it from a reset (first ``washout_samples`` not used). The rest is the test
    segment, which is where noise or spikes are added. The moving average needs no training.

    * :func:`esn_noise`: for each noise level n and repeat r, white Gaussian noise of standard
      deviation ``n * range(test signal)`` is added to the test input; both predictors make
      one-step predictions from the reset state with the detector's configured online RLS
      (``AnomalyConfig.adapt``, on by default and in flight; ``adapt=False`` freezes the trained
      readout) and the NRMSE of eq. (16) is computed against the clean
      next sample (``nrmse``) and, for reference, against the noisy next sample
      (``nrmse_noisy_target``), each over the test segment after the first ``skip`` samples,
      normalised by the range of the target used; the mean over the repeats is returned.
    * :func:`anomaly_mcc`: spikes ``m + beta sigma`` (eq. 17, sigma = standard deviation of the
      clean test signal) every ``period`` samples, on one signal at a time (optionally on top of
      extra white noise, ``noise_level``); the detector runs on
      the test segment from a reset with its trained spread and the configured online adaptation;
      MCC (eq. 18) of that channel's flags against the spike positions, scored after the first
      ``skip`` samples. ``mcc[method][signal][i_beta][i_period]``: outer index beta, inner period.

Signals from a real log (``fresh``, optional, both experiments): a dict ``name -> bool array``
marking the samples that are the signal's own (a slot of the 100 Hz grid that received a sample
of its stream); the other slots hold the last fresh value (zero-order hold, the predictors need an
input every step). Added noise is then drawn per fresh sample and held with it, spikes go on
fresh samples only (each nominal spike position moves to the next fresh sample, and the spike is
not held: in flight the slots between two position samples carry no measurement), and every
score (NRMSE, MCC) is taken over fresh samples only. Without ``fresh`` every sample is fresh.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Mapping

import numpy as np

from companion.base.config import load
from companion.core.anomaly import (AnomalyConfig, Detector, EsnPredictor, MovingAveragePredictor, NY, mcc, nrmse)
from companion.core.model import MEAS_NAMES
from companion.sources.ulog import zero_order_hold

SIGNALS = ("roll", "roll_rate", "y")
CHANNEL = {"roll": 0, "roll_rate": 1, "y": 7}  # index in MEAS_NAMES
LABELS = {"roll": "roll angle", "roll_rate": "roll rate", "y": "y position"}
METHODS = ("esn", "lpf")


def dev_signals(duration_s: float = 100.0, dt: float = 0.01, seed: int = 0,
                noise: tuple[float, float, float] = (0.001, 0.005, 0.005)) -> dict[str, np.ndarray]:
    """Development signals shaped like a lemniscate flight: y = 5 sin(t/3) cos(t/3) and the roll
    that produces its lateral acceleration (phi ~ -y''/g, a few degrees) with bursts of a 1.3 Hz
    attitude oscillation (a controller correcting), the roll rate its derivative. ``noise``: sensor
    noise std (rad, rad/s, m). Not flight data; the real logs replace these."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, dt)
    y = 5.0 * np.sin(t / 3.0) * np.cos(t / 3.0)
    ydd = -2.5 * (4.0 / 9.0) * np.sin(2.0 * t / 3.0)
    w = 2 * np.pi * 1.3
    a = np.pi / 20.0
    env = 0.01 * np.sin(a * t) ** 8  # one smooth burst every 20 s
    phi = -ydd / 9.81 + env * np.sin(w * t)
    denv = 0.08 * a * np.sin(a * t) ** 7 * np.cos(a * t)
    phid = -(-2.5 * (4.0 / 9.0) * (2.0 / 3.0) * np.cos(2.0 * t / 3.0)) / 9.81 + denv * np.sin(w * t) \
        + env * w * np.cos(w * t)
    out = {"roll": phi, "roll_rate": phid, "y": y}
    for (k, v), s in zip(out.items(), noise):
        out[k] = v + rng.normal(0.0, s, v.shape) if s > 0 else v
    return out


def _stack(signals: Mapping[str, np.ndarray]) -> np.ndarray:
    missing = [s for s in SIGNALS if s not in signals]
    if missing:
        raise ValueError(f"signals need keys {SIGNALS}; missing {missing}")
    n = {len(np.asarray(signals[s])) for s in SIGNALS}
    if len(n) != 1:
        raise ValueError(f"signals must have the same length, got {sorted(n)}")
    Y = np.zeros((n.pop(), NY))
    for s in SIGNALS:
        v = np.asarray(signals[s], dtype=float)
        if v.ndim != 1 or not np.all(np.isfinite(v)):
            raise ValueError(f"signal {s!r} must be a finite 1-D array")
        Y[:, CHANNEL[s]] = v
    return Y


def _fresh(fresh: Mapping[str, np.ndarray] | None, n: int) -> np.ndarray:
    """(n, NY) bool: which samples are the signal's own (``fresh[name]``; all when not given)."""
    F = np.ones((n, NY), dtype=bool)
    for s, m in (fresh or {}).items():
        if s not in CHANNEL:
            raise ValueError(f"fresh mask for unknown signal {s!r} (signals are {SIGNALS})")
        m = np.asarray(m, dtype=bool)
        if m.shape != (n,):
            raise ValueError(f"fresh mask of {s!r} has shape {m.shape}, the signals have {n} samples")
        F[:, CHANNEL[s]] = m
    return F


def _snap_to_fresh(truth: np.ndarray, fresh: np.ndarray) -> np.ndarray:
    """Spike positions moved to the next fresh sample (dropped past the last one)."""
    if fresh.all():
        return truth
    fi = np.flatnonzero(fresh)
    j = np.searchsorted(fi, np.flatnonzero(truth))
    out = np.zeros_like(truth)
    out[fi[j[j < fi.size]]] = True
    return out


def _split(Y: np.ndarray, train_frac: float, cfg: AnomalyConfig):
    n = int(round(train_frac * Y.shape[0]))
    if n <= cfg.washout_samples + 10 or Y.shape[0] - n < 100:
        raise ValueError(f"{Y.shape[0]} samples are too few for train_frac={train_frac}")
    return Y[:n], Y[n:]


def esn_noise(signals: Mapping[str, np.ndarray], noise_levels=None, repeats: int = 5, seed: int = 0,
              cfg: AnomalyConfig | None = None, train_frac: float = 0.5, skip: int = 300,
              adapt: bool | None = None, fresh: Mapping[str, np.ndarray] | None = None) -> dict:
    """Paper III-C / Fig. 5. Returns ``{"noise": [...], "nrmse": {esn|lpf: {signal: [...]}},
    "nrmse_noisy_target": (same), "protocol": {...}}`` (means over ``repeats``). ``fresh``: see
    the module docstring (signals of a real log)."""
    cfg = cfg or AnomalyConfig()
    adapt = cfg.adapt if adapt is None else bool(adapt)
    levels = np.round(np.arange(0, 101) * 0.01, 10) if noise_levels is None else np.asarray(noise_levels, float)
    Y = _stack(signals)
    train, test = _split(Y, train_frac, cfg)
    ftest = _fresh(fresh, Y.shape[0])[train.shape[0]:]
    held = not ftest.all()
    esn = EsnPredictor(cfg).fit(train)
    lpf = MovingAveragePredictor(cfg)
    rng = np.random.default_rng(seed)
    span = test.max(axis=0) - test.min(axis=0)
    res = {m: {s: np.zeros((len(levels), repeats)) for s in SIGNALS} for m in METHODS}
    res_n = copy.deepcopy(res)
    for i, lvl in enumerate(levels):
        for r in range(repeats):
            noisy = test + rng.normal(size=test.shape) * (lvl * span)
            if held:
                noisy = zero_order_hold(noisy, ftest)
            for m, pred in (("esn", esn), ("lpf", lpf)):
                p = copy.deepcopy(pred).predict_series(noisy, adapt=adapt) if adapt else \
                    pred.predict_series(noisy, adapt=False)
                for s in SIGNALS:
                    c = CHANNEL[s]
                    k = ftest[skip:, c]
                    res[m][s][i, r] = nrmse(p[skip:, c][k], test[skip:, c][k])
                    res_n[m][s][i, r] = nrmse(p[skip:, c][k], noisy[skip:, c][k])
    return {
        "noise": [float(v) for v in levels],
        "nrmse": {m: {s: res[m][s].mean(axis=1).tolist() for s in SIGNALS} for m in METHODS},
        "nrmse_noisy_target": {m: {s: res_n[m][s].mean(axis=1).tolist() for s in SIGNALS} for m in METHODS},
        "protocol": {"train_frac": train_frac, "skip": skip, "repeats": repeats, "seed": seed,
                     "adapt": adapt, "target": "clean next sample (nrmse); noisy (nrmse_noisy_target)",
                     "noise_std": "level * range of the clean test signal",
                     "n_train": int(train.shape[0]), "n_test": int(test.shape[0]),
                     "n_scored": {s: int(ftest[skip:, CHANNEL[s]].sum()) for s in SIGNALS},
                     "config": json.loads(cfg.model_dump_json())},
    }


def spike_mask(n: int, period: int, start: int) -> np.ndarray:
    mask = np.zeros(n, dtype=bool)
    mask[start::period] = True
    return mask


def anomaly_mcc(signals: Mapping[str, np.ndarray], periods=None, betas=None, seed: int = 0,
                cfg: AnomalyConfig | None = None, train_frac: float = 0.5, skip: int = 300,
                noise_level: float = 0.0, fresh: Mapping[str, np.ndarray] | None = None) -> dict:
    """Paper III-D / Fig. 6. Returns ``{"periods", "betas", "mcc": {esn|lpf: {signal:
    [[per period] per beta]}}, "confusion": (same nesting, dicts), "protocol"}``.

    ``seed`` seeds the ESN reservoirs and the optional extra white noise (``noise_level`` times
    the range of each clean test signal, added to the test segment before the spikes; the
    training segment stays as given). Spike positions are deterministic: every ``period``
    samples from ``skip + period // 2``. ``skip`` defaults to the detector's warm-up. ``fresh``:
    see the module docstring (signals of a real log)."""
    periods = list(range(10, 101, 10)) if periods is None else [int(p) for p in periods]
    betas = list(range(1, 11)) if betas is None else [float(b) for b in betas]
    base = cfg or AnomalyConfig()
    Y = _stack(signals)
    train, test = _split(Y, train_frac, base)
    ftest = _fresh(fresh, Y.shape[0])[train.shape[0]:]
    sigma = np.array([test[ftest[:, c], c].std() if ftest[:, c].any() else 0.0 for c in range(NY)])
    if noise_level > 0:
        rng = np.random.default_rng(seed)
        test = test + rng.normal(size=test.shape) * (noise_level * np.ptp(test, axis=0))
        if not ftest.all():
            test = zero_order_hold(test, ftest)
    dets = {}
    for m in METHODS:
        c = base.model_copy(update={"method": m, "seed": seed})
        dets[m] = Detector(c).train(train)
    out = {m: {s: [[0.0] * len(periods) for _ in betas] for s in SIGNALS} for m in METHODS}
    conf = {m: {s: [[None] * len(periods) for _ in betas] for s in SIGNALS} for m in METHODS}
    n = test.shape[0]
    for s in SIGNALS:
        c = CHANNEL[s]
        for j, per in enumerate(periods):
            truth = _snap_to_fresh(spike_mask(n, per, skip + per // 2), ftest[:, c])
            k = ftest[skip:, c]
            for i, beta in enumerate(betas):
                Yt = test.copy()
                Yt[truth, c] += beta * sigma[c]
                for m in METHODS:
                    det = copy.deepcopy(dets[m])
                    det.reset()
                    flags, _ = det.run(Yt)
                    f, tr = flags[skip:, c][k], truth[skip:][k]
                    out[m][s][i][j] = mcc(f, tr)
                    conf[m][s][i][j] = {"tp": int(np.sum(f & tr)), "fp": int(np.sum(f & ~tr)),
                                        "tn": int(np.sum(~f & ~tr)), "fn": int(np.sum(~f & tr))}
    return {"periods": periods, "betas": betas, "mcc": out, "confusion": conf,
            "protocol": {"nesting": "mcc[method][signal][i_beta][i_period]", "train_frac": train_frac,
                         "noise_level": noise_level,
                         "skip": skip, "seed": seed, "sigma": {s: float(sigma[CHANNEL[s]]) for s in SIGNALS},
                         "spike_start": "skip + period // 2", "n_test": int(n),
                         "n_scored": {s: int(ftest[skip:, CHANNEL[s]].sum()) for s in SIGNALS},
                         "config": json.loads(base.model_dump_json())}}


# --------------------------------------------------------------------------- summaries
def fraction_esn_ge_lpf(res: dict, tol: float = 1e-12) -> float:
    """Share of (signal, beta, period) cells where the ESN's MCC >= the moving average's."""
    a = np.array([res["mcc"]["esn"][s] for s in SIGNALS])
    b = np.array([res["mcc"]["lpf"][s] for s in SIGNALS])
    return float(np.mean(a >= b - tol))


def fraction_esn_below_lpf(res: dict) -> dict[str, float]:
    """Per signal, the share of noise levels where the ESN's NRMSE < the moving average's."""
    return {s: float(np.mean(np.array(res["nrmse"]["esn"][s]) < np.array(res["nrmse"]["lpf"][s])))
            for s in SIGNALS}


# --------------------------------------------------------------------------- plots
def save_json(res: dict, path: str | Path) -> Path:
    path = Path(path)
    path.write_text(json.dumps(res, indent=1))
    return path


def _read(res_or_path) -> dict:
    if isinstance(res_or_path, (str, Path)):
        return json.loads(Path(res_or_path).read_text())
    return res_or_path


def plot_noise(res_or_path, png: str | Path, key: str = "nrmse") -> Path:
    """Fig. 5: NRMSE against noise level, one panel per signal, ESN and moving average."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = _read(res_or_path)
    noise = 100 * np.asarray(res["noise"])
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), constrained_layout=True)
    for ax, s, tag in zip(axes, SIGNALS, "abc"):
        ax.plot(noise, res[key]["esn"][s], label="ESN")
        ax.plot(noise, res[key]["lpf"][s], label="moving average (10)")
        if not np.any(np.isfinite(res[key]["esn"][s])):  # a constant signal has no range to normalise by
            ax.text(0.5, 0.5, "NRMSE undefined:\nthe signal is constant", transform=ax.transAxes, ha="center")
        ax.set_title(f"({tag}) {LABELS[s]}")
        ax.set_xlabel("white noise [% of signal range]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("NRMSE")
    axes[0].legend()
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return Path(png)


def plot_mcc(res_or_path, png: str | Path) -> Path:
    """Fig. 6: MCC heatmaps, rows ESN / moving average, columns roll, roll rate, y;
    horizontal axis beta, vertical axis spike period."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = _read(res_or_path)
    periods, betas = res["periods"], res["betas"]
    fig, axes = plt.subplots(2, 3, figsize=(12, 7), constrained_layout=True)
    im = None
    for r, (m, name) in enumerate((("esn", "a) ESN"), ("lpf", "b) moving average"))):
        for c, s in enumerate(SIGNALS):
            ax = axes[r, c]
            M = np.asarray(res["mcc"][m][s]).T  # rows period, columns beta
            im = ax.imshow(M, origin="lower", vmin=-1, vmax=1, cmap="viridis", aspect="auto")
            ax.set_xticks(range(len(betas)), [f"{b:g}" for b in betas])
            ax.set_yticks(range(len(periods)), [str(p) for p in periods])
            for (pi, bi), v in np.ndenumerate(M):
                ax.text(bi, pi, f"{v:.2f}", ha="center", va="center", fontsize=6,
                        color="k" if v > 0.3 else "w")
            ax.set_title(f"{name}: {LABELS[s]}")
            ax.set_xlabel("spike amplitude beta [sigma]")
            if c == 0:
                ax.set_ylabel("spike period [samples]")
    fig.colorbar(im, ax=axes, shrink=0.6, label="MCC")
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return Path(png)


def redraw(kind: str, d: str | Path) -> list[Path]:
    """Redraw the figure of a result directory holding ``summary.json`` (``esn-noise`` -> Fig. 5,
    ``anomaly-mcc`` -> Fig. 6, ``sensor-faults`` -> fault estimates and errors, ``esn-real`` ->
    Fig. 5 and Fig. 6 of a real log and its signals with their flags)."""
    d = Path(d)
    src = d / "summary.json"
    if kind == "esn-noise":
        return [plot_noise(src, d / "fig5_esn_noise.png")]
    if kind == "anomaly-mcc":
        return [plot_mcc(src, d / "fig6_anomaly_mcc.png")]
    if kind == "sensor-faults":
        from companion.experiments import sensor_faults

        return sensor_faults.plot(d)
    if kind == "esn-real":
        from companion.experiments import esn_real

        return esn_real.plot(d)
    raise ValueError(f"no anomaly figure for experiment kind {kind!r}")


# --------------------------------------------------------------------------- simulated flights
#: Sensor noise of the training and test flights: configs/scenarios/asymmetric.yaml (the
#: estimator's nominal R: 3 mrad, 10 mrad/s, 1 cm).
NOISE_SCENARIO = "asymmetric"
#: The training flights of the shipped detector: (scenario, seed, duration_s or None = the
#: scenario's). Lemniscate (the paper's reference), the eq. (15) faults (fault transients and the
#: fault-triggered excitation), a waypoint square with a yaw turn, and hover. Their seeds differ
#: from every experiment's (test flights use 7 and 3000+).
TRAINING_FLIGHTS = (("lemniscate", 101, 60.0), ("asymmetric", 102, 100.0), ("waypoints", 103, None),
                    ("hover", 104, None))


def flight_noise():
    

    return load("scenario", NOISE_SCENARIO).plant.sensor_noise


def noisy_flight_task(spec: dict) -> dict:
    """One in-process flight (picklable spec: ``scenario``, ``seed``, optional ``duration_s``,
    ``estimator`` (aekf), ``anomaly`` (none), ``sensor_noise`` (dict; default that of
    :data:`NOISE_SCENARIO`), ``keep`` (array names to return)). Returns ``{"summary", <keep>...}``."""
    
    from companion.experiments.flight import fly

    scn = load("scenario", spec["scenario"])
    noise = spec.get("sensor_noise") or flight_noise().model_dump()
    upd = {"plant": scn.plant.model_copy(update={"sensor_noise": type(scn.plant.sensor_noise)(**noise)})}
    if spec.get("duration_s"):
        upd["duration_s"] = float(spec["duration_s"])
    scn = scn.model_copy(update=upd)
    res = fly(scn, estimator=spec.get("estimator", "aekf"), anomaly=spec.get("anomaly", "none"),
              seed=spec["seed"])
    out = {"summary": res.summary}
    for k in spec.get("keep", ("y",)):
        out[k] = res.arrays[k]
    return out


def training_flights(flights=TRAINING_FLIGHTS, workers=None, scheduler=None, progress=True,
                     duration_scale: float = 1.0) -> list[np.ndarray]:
    """Fly the training flights (through the campaign runner); their (T, 9) measurements."""
    
    from companion.experiments.runner import run_tasks

    specs = []
    for name, seed, dur in flights:
        d = dur if dur is not None else load("scenario", name).duration_s
        specs.append({"scenario": name, "seed": seed, "duration_s": d * duration_scale, "keep": ("y",)})
    res = run_tasks(noisy_flight_task, specs, workers=workers, scheduler=scheduler, progress=progress,
                    desc="training flights")
    crashed = [s["scenario"] for s, r in zip(specs, res) if r["summary"]["crashed"]]
    if crashed:
        raise RuntimeError(f"training flights crashed: {crashed}")
    return [r["y"] for r in res]


def train_detector(out: str | Path | None = None, kind: str = "esn", cfg: AnomalyConfig | None = None,
                   flights=TRAINING_FLIGHTS, workers=None, scheduler=None, progress=True,
                   duration_scale: float = 1.0) -> dict:
    """Train a detector of ``kind`` on simulated flights and save it to ``out`` (default: the
    shipped file, ``configs/detectors/<kind>_default.npz``). Returns a summary (JSON-ready)."""
    from companion.detector_files import default_detector_path, open_detector, save_detector

    out = Path(out) if out is not None else default_detector_path(kind)
    out.parent.mkdir(parents=True, exist_ok=True)
    Ys = training_flights(flights, workers=workers, scheduler=scheduler, progress=progress,
                          duration_scale=duration_scale)
    det = open_detector(kind, cfg=cfg, path=False).train(Ys)
    save_detector(det, out)
    return {"kind": "train-detector", "detector": kind, "path": str(out),
            "flights": [{"scenario": n, "seed": s, "samples": int(y.shape[0])} for (n, s, _), y in zip(flights, Ys)],
            "sensor_noise": flight_noise().model_dump(), "duration_scale": duration_scale,
            "samples": int(sum(y.shape[0] for y in Ys)),
            "spread0": dict(zip(MEAS_NAMES, det.spread0.tolist())),
            "file_bytes": out.stat().st_size}


#: The flight whose roll, roll rate and y are the signals of III-C and III-D.
SIGNAL_FLIGHT = {"scenario": "lemniscate", "seed": 7, "duration_s": 100.0}


def flight_signals(duration_s: float = SIGNAL_FLIGHT["duration_s"], seed: int = SIGNAL_FLIGHT["seed"],
                   scenario: str = SIGNAL_FLIGHT["scenario"], scheduler: str | None = None,
                   progress: bool = True) -> tuple[dict[str, np.ndarray], dict]:
    """Roll, roll rate and y measured on a simulated lemniscate flight (AEKF-based MPC, sensor
    noise of :data:`NOISE_SCENARIO`), flown through the campaign runner (in-process, or on the
    Dask ``scheduler``). Returns (signals, description)."""
    from companion.experiments.runner import run_tasks

    spec = {"scenario": scenario, "seed": seed, "duration_s": duration_s, "keep": ("t", "y")}
    (r,) = run_tasks(noisy_flight_task, [spec], workers=1, scheduler=scheduler, progress=progress,
                     desc="signal flight")
    if r["summary"]["crashed"]:
        raise RuntimeError(f"signal flight crashed: {spec}")
    y = r["y"]
    sig = {s: y[:, CHANNEL[s]].copy() for s in SIGNALS}
    return sig, {**spec, "estimator": "aekf", "sensor_noise": flight_noise().model_dump(),
                 "samples": int(y.shape[0]), "rmse_xyz_m": r["summary"]["rmse_xyz_m"]}


# --------------------------------------------------------------------------- experiment runs
def _signals_for(out: Path, signals, flight: dict | None):
    """Signals given, or measured on :data:`SIGNAL_FLIGHT` (overridable); saved to arrays.npz."""
    if signals is None:
        signals, source = flight_signals(**(flight or {}))
    else:
        source = {"given": True}
    np.savez_compressed(out / "arrays.npz", **{s: np.asarray(signals[s], float) for s in SIGNALS})
    return signals, source


def run_esn_noise(out: str | Path, signals=None, flight: dict | None = None, **kw) -> dict:
    """III-C on flight signals: fly (unless ``signals``), save arrays.npz + summary.json
    (``kind: esn-noise``), then draw Fig. 5. ``kw`` go to :func:`esn_noise`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    signals, source = _signals_for(out, signals, flight)
    res = esn_noise(signals, **kw)
    below = fraction_esn_below_lpf(res)
    res = {"kind": "esn-noise", **res, "signals_source": source,
           "esn_below_lpf_fraction": below,
           "target_roll_and_y_below_everywhere": bool(below["roll"] == 1.0 and below["y"] == 1.0)}
    save_json(res, out / "summary.json")
    redraw("esn-noise", out)
    return res


def run_anomaly_mcc(out: str | Path, signals=None, flight: dict | None = None, **kw) -> dict:
    """III-D on flight signals: fly (unless ``signals``), save arrays.npz + summary.json
    (``kind: anomaly-mcc``), then draw Fig. 6. ``kw`` go to :func:`anomaly_mcc`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    signals, source = _signals_for(out, signals, flight)
    res = anomaly_mcc(signals, **kw)
    frac = fraction_esn_ge_lpf(res)
    per = {s: float(np.mean(np.array(res["mcc"]["esn"][s]) >= np.array(res["mcc"]["lpf"][s]) - 1e-12))
           for s in SIGNALS}
    means = {m: {s: float(np.mean(res["mcc"][m][s])) for s in SIGNALS} for m in METHODS}
    res = {"kind": "anomaly-mcc", **res, "signals_source": source, "esn_ge_lpf_fraction": frac,
           "esn_ge_lpf_fraction_per_signal": per, "mean_mcc": means,
           "target_esn_ge_lpf_in_70pct": bool(frac >= 0.7)}
    save_json(res, out / "summary.json")
    redraw("anomaly-mcc", out)
    return res
