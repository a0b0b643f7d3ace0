"""``companion experiment esn-real``: the anomaly detector (and optionally the estimator) on a
real PX4 flight log.

Source: :mod:`companion.sources.ulog` (roll, roll rate, y and the other six channels on the
100 Hz grid, NaN in slots without a sample of their own). The first half of the log trains, the
second half is scored, with the Fig. 5 and Fig. 6 protocols of
:mod:`companion.experiments.anomaly_exp` (their functions, not copies):

* Fig. 5: one-step NRMSE of the ESN and of the moving average at the log's own noise (level 0)
  and with added white noise of 1-50 % of each signal's range;
* Fig. 6: MCC of spike detection, spikes of beta sigma every ``period`` samples injected into the
  real test signals, ESN and moving-average detectors;
* false alarms: the configured detector (``configs/anomaly.yaml``) on the untouched second half,
  per channel (all nine), trained on the first half; and the shipped detector (trained on
  simulated flights, what ``companion run`` flies) on the same samples, for reference.

How slots without a sample enter a 100 Hz ESN (decision): a zero-order hold of the channel's
last sample, and every score is taken on fresh samples only. The position stream comes at 10 Hz
(9 slots in 10 empty) and the 94 Hz attitude leaves 13 % of the slots empty; the reservoir needs
an input every step, and a held value is what a sample-and-hold front end gives it. A held copy
is not a measurement, so it is never scored: a prediction error or a flag there would count the
resampling, not the detector. (In flight the companion hands the detector NaN for such slots
instead, which it flags as missing and replaces by its own prediction; training needs finite
inputs, hence the hold here.)

Saved first: ``arrays.npz`` (the grid, the raw 9-channel measurement with NaN, the held input,
the flags of the false-alarm run, the Fig. 5 and Fig. 6 arrays), ``summary.json`` (kind
``esn-real``), ``config.json``; then the figures, drawn from those files (``companion plot DIR``
redraws them).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from companion.base.config import load
from companion.core.anomaly import AnomalyConfig
from companion.detector_files import open_detector
from companion.core.model import MEAS_NAMES
from companion.experiments import anomaly_exp as ax
from companion.sources import ulog as ul

FALSE_ALARM_TARGET = 0.005
TRAIN_FRAC = 0.5


def min_duration_s(cfg: AnomalyConfig, dt: float = ul.DT) -> float:
    """The shortest log the protocol can score: two halves, each a warm-up plus 2 s."""
    return 2.0 * (cfg.warmup_samples * dt + 2.0)


def log_signals(log: ul.FlightLog) -> tuple[dict, dict, np.ndarray]:
    """(signals, fresh masks) for the Fig. 5 / Fig. 6 functions and the held (T, 9) input."""
    fresh = log.fresh
    missing = [MEAS_NAMES[c] for c in range(9) if not fresh[:, c].any()]
    if missing:
        raise ul.ULogError(f"{log.path}: channel(s) {', '.join(missing)} have no sample in the common span")
    held = ul.zero_order_hold(np.nan_to_num(log.y), fresh)
    signals = {s: held[:, ax.CHANNEL[s]].copy() for s in ax.SIGNALS}
    masks = {s: fresh[:, ax.CHANNEL[s]].copy() for s in ax.SIGNALS}
    return signals, masks, held


def false_alarms(held: np.ndarray, fresh: np.ndarray, cfg: AnomalyConfig, train_frac: float = TRAIN_FRAC,
                 shipped: bool = False) -> tuple[dict, np.ndarray]:
    """Flags of the configured ESN detector on the untouched second half (trained on the first
    half, or the shipped detector with ``shipped``), counted on fresh samples after the warm-up.
    Returns (per-channel summary, flags (T_test, 9))."""
    n = int(round(train_frac * held.shape[0]))
    train, test, ftest = held[:n], held[n:], fresh[n:]
    det = open_detector("esn", cfg=cfg, path=None if shipped else False, train=None if shipped else train)
    det.reset()
    flags, _ = det.run(test)
    skip = cfg.warmup_samples
    out = {}
    for c, name in enumerate(MEAS_NAMES):
        k = ftest[skip:, c]
        nf = int(np.sum(flags[skip:, c] & k))
        ns = int(k.sum())
        out[name] = {"flags": nf, "scored": ns, "rate": nf / ns if ns else float("nan")}
    return out, flags


def signal_ranges(log: ul.FlightLog, train_frac: float = TRAIN_FRAC) -> dict:
    """Range and standard deviation of each signal on the fresh samples of the test half."""
    n = int(round(train_frac * log.y.shape[0]))
    out = {}
    for s in ax.SIGNALS:
        v = log.y[n:, ax.CHANNEL[s]]
        v = v[np.isfinite(v)]
        out[s] = {"range": float(np.ptp(v)) if v.size else float("nan"), "std": float(v.std()) if v.size else float("nan"),
                  "distinct_values": int(np.unique(v).size)}
    return out


def run(ulog_path: str | Path, out: str | Path, levels=None, trials: int = 5, periods=None, betas=None,
        seed: int = 0, cfg: AnomalyConfig | None = None, estimator: bool = False,
        vehicle: str | None = None) -> dict:
    """The experiment (module docstring); returns the summary (also in ``out/summary.json``)."""
    out = Path(out)
    cfg = cfg or load("anomaly")
    log = ul.load(ulog_path, min_duration_s=min_duration_s(cfg), motors=estimator)
    signals, masks, held = log_signals(log)
    levels = np.round(np.arange(0, 51) * 0.01, 10) if levels is None else np.asarray(levels, float)
    est = None
    if estimator:  # first: a wrong vehicle file fails before the long part
        from companion.experiments import aekf_real

        est = aekf_real.run(log, vehicle=vehicle)
    out.mkdir(parents=True, exist_ok=True)
    fig5 = ax.esn_noise(signals, noise_levels=levels, repeats=trials, seed=seed, cfg=cfg, train_frac=TRAIN_FRAC,
                        skip=cfg.warmup_samples, fresh=masks)
    fig6 = ax.anomaly_mcc(signals, periods=periods, betas=betas, seed=seed, cfg=cfg, train_frac=TRAIN_FRAC,
                          skip=cfg.warmup_samples, fresh=masks)
    fa, flags = false_alarms(held, log.fresh, cfg)
    fa_shipped, _ = false_alarms(held, log.fresh, cfg, shipped=True)
    below = {s: [bool(e < m) for e, m in zip(fig5["nrmse"]["esn"][s], fig5["nrmse"]["lpf"][s])] for s in ax.SIGNALS}
    ranges = signal_ranges(log)
    constant = [s for s in ax.SIGNALS if not ranges[s]["range"] > 0]  # NRMSE undefined, spikes of 0 sigma
    varying = [s for s in ax.SIGNALS if s not in constant]
    ge = {s: np.array(fig6["mcc"]["esn"][s]) >= np.array(fig6["mcc"]["lpf"][s]) - 1e-12 for s in ax.SIGNALS}
    n_train = int(round(TRAIN_FRAC * log.y.shape[0]))
    arrays = {"t": log.t, "y": log.y, "y_held": held, "fresh": log.fresh, "n_train": np.array(n_train),
              "flags_test": flags, "noise": np.asarray(fig5["noise"]),
              **{f"nrmse_{m}_{s}": np.asarray(fig5["nrmse"][m][s]) for m in ax.METHODS for s in ax.SIGNALS},
              **{f"mcc_{m}_{s}": np.asarray(fig6["mcc"][m][s]) for m in ax.METHODS for s in ax.SIGNALS}}
    summary = {
        "kind": "esn-real",
        "source": {"file": Path(ulog_path).name, "rate_source": log.rate_source, "duration_s": log.duration_s,
                   "samples": int(log.y.shape[0]), "n_train": n_train, **log.info},
        "gaps": log.gap_summary(),
        "signal_ranges_test": ranges,
        "constant_signals": constant,
        "fig5": fig5, "fig6": fig6,
        "false_alarms": fa, "false_alarms_shipped_detector": fa_shipped,
        "targets": {
            "nrmse_esn_below_lpf_every_level": {s: bool(all(below[s])) for s in ax.SIGNALS},
            "nrmse_levels_esn_below_lpf": {s: int(sum(below[s])) for s in ax.SIGNALS},
            "nrmse_levels": len(levels),
            "mcc_esn_ge_lpf_fraction": ax.fraction_esn_ge_lpf(fig6),
            "mcc_esn_ge_lpf_fraction_per_signal": {s: float(np.mean(ge[s])) for s in ax.SIGNALS},
            # a constant signal's cells are ties at MCC 0 (no spike can be injected): without them
            "mcc_esn_ge_lpf_fraction_varying_signals": float(np.mean([ge[s] for s in varying])) if varying else None,
            "mcc_target_met": bool(ax.fraction_esn_ge_lpf(fig6) >= 0.7),
            "false_alarm_max_rate": max((v["rate"] for v in fa.values() if v["scored"]), default=float("nan")),
            "false_alarm_channels_over_target": [k for k, v in fa.items() if v["scored"] and v["rate"] > FALSE_ALARM_TARGET],
        },
    }
    if est is not None:
        summary["estimator"] = est.pop("summary")
        arrays.update(est)
    np.savez_compressed(out / "arrays.npz", **arrays)
    ax.save_json(summary, out / "summary.json")
    ax.save_json({"ulog": str(ulog_path), "levels": [float(v) for v in levels], "trials": trials,
                  "periods": fig6["periods"], "betas": fig6["betas"], "seed": seed, "train_frac": TRAIN_FRAC,
                  "anomaly": json.loads(cfg.model_dump_json()), "estimator": estimator, "vehicle": vehicle,
                  "dt_s": log.dt, "gap_factor": log.info["gap_factor"]}, out / "config.json")
    plot(out)
    return summary


# --------------------------------------------------------------------------- figures
def plot(d: str | Path) -> list[Path]:
    """Fig. 5 and Fig. 6 of the real log (the anomaly_exp drawers on the saved summary), the real
    signals with the detector's flags, and the estimator's fault estimates when it ran."""
    d = Path(d)
    summary = json.loads((d / "summary.json").read_text())
    paths = [ax.plot_noise(summary["fig5"], d / "fig5_esn_noise_real.png"),
             ax.plot_mcc(summary["fig6"], d / "fig6_anomaly_mcc_real.png"),
             plot_flags(d)]
    if "estimator" in summary:
        from companion.experiments import aekf_real

        paths.append(aekf_real.plot(d))
    return paths


def plot_flags(d: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with np.load(d / "arrays.npz") as z:
        t, y, fresh, n, flags = z["t"], z["y"], z["fresh"], int(z["n_train"]), z["flags_test"]
    units = {"roll": "rad", "roll_rate": "rad/s", "y": "m"}
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True, constrained_layout=True)
    for a, s in zip(axes, ax.SIGNALS):
        c = ax.CHANNEL[s]
        k = fresh[:, c]
        a.plot(t[k], y[k, c], ".", ms=1.5, color="C0", label="log samples")
        f = np.zeros_like(k)
        f[n:] = flags[:, c] & fresh[n:, c]
        a.plot(t[f], y[f, c], "x", color="C3", ms=6, label=f"flagged ({int(f.sum())})")
        a.axvline(t[n], color="k", lw=0.8, ls="--")
        a.set_ylabel(f"{ax.LABELS[s]} [{units[s]}]")
        a.grid(alpha=0.3)
    axes[0].set_title("real log: first half trains the ESN (left of the dashed line), second half scored")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time from the first common sample [s]")
    png = d / "real_signals_flags.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


__all__ = ["run", "plot", "false_alarms", "log_signals", "min_duration_s"]
