"""Experiment ``sensor-faults``: the eq. (15) actuator faults plus measurement spikes
(configs/scenarios/sensor_faults.yaml); the AEKF-based MPC with anomaly gating (ESN, optionally
the moving average) against the same AEKF without gating, over several noise seeds.

Each flight is a task of the campaign runner (local processes or Dask). The same seed gives the
same sensor noise and the same spikes to every method, so the comparison is paired.

Metrics per flight
    * ``rmse_xyz_m``: position RMSE (eq. 14) against the reference.
    * ``fault_error``: mean over time and motors of |theta_hat - theta| over the whole flight
      (``mean_abs``, the target's metric), and the largest |error| over the last 5 s of each fault
      segment (``settled_max_abs``).
    * detection against the plant's ground truth (``true_anomaly``): confusion and MCC over all
      channels after the detector's warm-up.

``arrays.npz``: ``t``, ``theta`` (truth, T x 6), ``theta_hat`` (method x trial x T x 6, every
``stride``-th sample), ``rmse``, ``fault_mean_abs``, ``fault_settled`` (method x trial),
``methods``, ``seeds``. ``summary.json`` (``kind: sensor-faults``) holds the per-method means
and the ratio no-gating / ESN of the fault-estimate error.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from companion.base.config import load
from companion.core.anomaly import confusion, mcc
from companion.experiments.execution import run_tasks
from companion.experiments.figures import pyplot, register
from companion.experiments.flight import fly

SCENARIO = "sensor_faults"
SEED0 = 3000
SETTLED_WINDOW_S = 5.0


def sensor_fault_task(spec: dict) -> dict:
    """One flight of the scenario with ``spec["anomaly"]`` gating (picklable; runs in a worker)."""
    scn = load("scenario", spec["scenario"])
    if spec.get("duration_s"):
        scn = scn.model_copy(update={"duration_s": float(spec["duration_s"])})
    res = fly(scn, estimator="aekf", anomaly=spec["anomaly"], seed=spec["seed"])
    a = res.arrays
    t, th, th_hat = a["t"], a["theta"], a["theta_hat"]
    changes = [s.t_s for s in scn.actuator_faults if s.t_s < t[-1]]
    bounds = changes + [float(t[-1]) + 1e-9]
    settled = [float(np.max(np.abs(th_hat[m] - th[m]))) for m in
               ((t >= bounds[c + 1] - SETTLED_WINDOW_S) & (t < bounds[c + 1]) for c in range(len(changes)))
               if m.any()]
    warm = t >= spec.get("score_from_s", 3.0)
    f, tr = a["flags"][warm].astype(bool), a["true_anomaly"][warm].astype(bool)
    stride = int(spec.get("stride", 10))
    return {"summary": res.summary, "t": t[::stride], "theta": th[::stride], "theta_hat": th_hat[::stride],
            "rmse": float(res.summary["rmse_xyz_m"]), "crashed": bool(res.summary["crashed"]),
            "fault_mean_abs": float(np.mean(np.abs(th_hat - th))),
            "fault_settled": max(settled) if settled else float("nan"),
            "confusion": confusion(f, tr), "mcc": mcc(f, tr),
            "spikes_per_channel": tr.sum(axis=0).tolist(), "flags_per_channel": f.sum(axis=0).tolist()}


def run(out: str | Path, trials: int = 5, methods=("esn", "none"), scenario: str = SCENARIO,
        duration_s: float | None = None, workers=None, scheduler=None, progress: bool = True,
        stride: int = 10) -> dict:
    """Fly ``trials`` seeds for each method, save arrays + summary, then plot. Returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    methods = tuple(methods)
    if "none" not in methods or not any(m != "none" for m in methods):
        raise ValueError(f"methods must include 'none' and a gating method, got {methods}")
    seeds = [SEED0 + i for i in range(trials)]
    specs = [{"scenario": scenario, "anomaly": m, "seed": s, "duration_s": duration_s, "stride": stride}
             for m in methods for s in seeds]
    t0 = time.perf_counter()
    res = run_tasks(sensor_fault_task, specs, workers=workers, scheduler=scheduler, progress=progress,
                    desc="sensor faults")
    wall = time.perf_counter() - t0
    M, N = len(methods), len(seeds)
    grid = {k: np.full((M, N), np.nan) for k in ("rmse", "fault_mean_abs", "fault_settled", "mcc")}
    crashed = np.zeros((M, N), bool)
    n = min(len(r["t"]) for r in res)
    th_hat = np.full((M, N, n, res[0]["theta"].shape[1]), np.nan)
    per = {m: [] for m in methods}
    for spec, r in zip(specs, res):
        i, j = methods.index(spec["anomaly"]), seeds.index(spec["seed"])
        for k in grid:
            grid[k][i, j] = r[k]
        crashed[i, j] = r["crashed"]
        th_hat[i, j] = r["theta_hat"][:n]
        per[spec["anomaly"]].append({"seed": spec["seed"], "rmse_xyz_m": r["rmse"], "crashed": r["crashed"],
                                     "fault_mean_abs": r["fault_mean_abs"], "fault_settled_max_abs": r["fault_settled"],
                                     "confusion": r["confusion"], "mcc": r["mcc"],
                                     "flags_per_channel": r["flags_per_channel"],
                                     "spikes_per_channel": r["spikes_per_channel"]})
    summary = {"kind": "sensor-faults", "scenario": scenario, "methods": list(methods), "seeds": seeds,
               "trials": trials, "duration_s": float(res[0]["summary"]["duration_s"]), "wall_s": wall,
               "flights": len(specs),
               "metrics": "rmse_xyz_m: eq. (14); fault_mean_abs: mean over time and motors of "
                          "|theta_hat - theta|, whole flight; fault_settled_max_abs: largest |error| over the "
                          f"last {SETTLED_WINDOW_S:g} s of each fault segment; mcc / confusion: flags against "
                          "the injected spikes, all channels, after 3 s",
               "per_flight": per}
    for i, m in enumerate(methods):
        summary[m] = {"rmse_xyz_m": float(np.mean(grid["rmse"][i])),
                      "fault_mean_abs": float(np.mean(grid["fault_mean_abs"][i])),
                      "fault_settled_max_abs": float(np.mean(grid["fault_settled"][i])),
                      "mcc": float(np.mean(grid["mcc"][i])), "crashed": int(crashed[i].sum())}
    base = summary["none"]["fault_mean_abs"]
    summary["fault_error_ratio_none_over"] = {m: base / summary[m]["fault_mean_abs"] for m in methods if m != "none"}
    if "esn" in methods:
        summary["target_esn_halves_fault_error"] = bool(summary["fault_error_ratio_none_over"]["esn"] >= 2.0)
    np.savez_compressed(out / "arrays.npz", t=res[0]["t"][:n], theta=res[0]["theta"][:n], theta_hat=th_hat,
                        methods=np.array(methods), seeds=np.array(seeds), crashed=crashed, **grid)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    plot(out)
    return summary


LABEL = {"esn": "AEKF + ESN gating", "lpf": "AEKF + moving-average gating", "none": "AEKF, no gating"}


@register("sensor-faults")
def plot(d: str | Path) -> list[Path]:
    """Fault estimates (mean over seeds) of every method against the truth, one panel per motor,
    and the per-seed fault-estimate error and position RMSE."""
    plt = pyplot()
    d = Path(d)
    with np.load(d / "arrays.npz") as z:
        t, theta, est = z["t"], z["theta"], z["theta_hat"]
        methods = [str(m) for m in z["methods"]]
        fe, rm = z["fault_mean_abs"], z["rmse"]
    fig, axs = plt.subplots(6, 1, sharex=True, figsize=(7, 9))
    for i, ax in enumerate(axs):
        ax.plot(t, theta[:, i], "k--", lw=1, label="true")
        for k in reversed(range(len(methods))):  # no gating underneath, ESN on top
            ax.plot(t, np.nanmean(est[k, :, :, i], axis=0), f"C{k}", lw=0.8, label=LABEL.get(methods[k], methods[k]))
        ax.set_ylabel(f"theta {i + 1}")
        ax.set_ylim(-0.05, 0.4)
        ax.grid(alpha=0.3)
    axs[0].legend(ncol=2, fontsize=7)
    axs[-1].set_xlabel("time [s]")
    fig.suptitle("fault estimates with measurement spikes (mean over seeds)", fontsize=10)
    fig.tight_layout()
    p1 = d / "sensor_faults_estimates.png"
    fig.savefig(p1, dpi=85)
    plt.close(fig)

    fig = plt.figure(figsize=(9, 5.6))
    ax_t = fig.add_subplot(2, 1, 1)
    for k, m in enumerate(methods):
        err = np.nanmean(np.abs(est[k] - theta[None]), axis=(0, 2))
        ax_t.plot(t, err, f"C{k}", lw=0.8, label=LABEL.get(m, m))
    ax_t.set_ylabel("mean |theta_hat - theta|")
    ax_t.set_xlabel("time [s]")
    ax_t.grid(alpha=0.3)
    ax_t.legend(fontsize=7)
    axs = [fig.add_subplot(2, 2, 3), fig.add_subplot(2, 2, 4)]
    x = np.arange(fe.shape[1])
    w = 0.8 / len(methods)
    for k, m in enumerate(methods):
        axs[0].bar(x + k * w, fe[k], w, label=LABEL.get(m, m), color=f"C{k}")
        axs[1].bar(x + k * w, rm[k], w, color=f"C{k}")
    axs[0].set_ylabel("fault error, flight mean")
    axs[1].set_ylabel("position RMSE [m]")
    for ax in axs:
        ax.set_xlabel("seed")
        ax.set_xticks(x + 0.4 - w / 2, [str(v) for v in x])
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    p2 = d / "sensor_faults_errors.png"
    fig.savefig(p2, dpi=100)
    plt.close(fig)
    return [p1, p2]
