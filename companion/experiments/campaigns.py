"""The paper's fault experiments (section III-A, Fig. 3; III-B, Fig. 4) as campaigns of flights.

Each campaign writes ``arrays.npz`` (everything the figures need) and ``summary.json`` first, then
draws its figures from the saved arrays; ``companion plot DIR`` redraws them.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from companion.base.config import dump, load
from companion.core.model import POS_IDX
from companion.experiments.execution import run_tasks
from companion.experiments.figures import pyplot, register
from companion.experiments.flight import fly_branches
from sim_bridge.plant.faults import FaultSchedule
from sim_bridge.plants import controller_vehicle, resolve as resolve_plant

RECOVERY_M = 0.5  # mean position error over the last 5 s at most this: recovered
TRAJ_LEVELS = (0.0, 0.05, 0.10, 0.40)  # the paper's Fig. 3 right-hand panels
SETTLE_TOL = 0.02


# ----------------------------------------------------------------------------- tasks
#: What a flight spec sets besides its fault: flights equal in all of these fly the same until the
#: fault (``run_flights`` flies that part once for them).
FLIGHT_KEYS = ("scenario", "duration_s", "controller", "controller_kind", "cascade_config", "estimator",
               "anomaly", "seed", "plant", "t_fault")
PER_TASK = 8  # flights of one such group per task (enough tasks to keep the workers evenly busy)


def _split(spec: dict) -> tuple[dict, dict]:
    """A flight spec as (its :data:`FLIGHT_KEYS`, the rest: its fault and what it keeps)."""
    return ({k: v for k, v in spec.items() if k in FLIGHT_KEYS},
            {k: v for k, v in spec.items() if k not in FLIGHT_KEYS})


def _fault_of(flight: dict, t_fault: float) -> FaultSchedule | None:
    if "theta" in flight:  # per-motor levels
        return FaultSchedule.constant(flight["theta"], len(flight["theta"]), t_fault)
    if "level" in flight:  # the same level on every motor
        return FaultSchedule.constant(flight["level"], 6, t_fault)
    return None


def _kept(res, spec: dict) -> dict:
    out = {"summary": res.summary}
    stride = spec.get("stride", 0)
    if stride:
        for k in spec.get("keep", ()):
            out[k] = res.arrays[k][::stride]
    return out


def flights_task(spec: dict) -> list[dict]:
    """The flights ``spec["flights"]`` (each a level or per-motor theta, and what it keeps) with the
    settings of ``spec`` (:data:`FLIGHT_KEYS`), the part before their faults flown once
    (:func:`companion.experiments.flight.fly_branches`); runs in a worker process."""
    scn = load("scenario", spec["scenario"])
    if spec.get("duration_s"):
        scn = scn.model_copy(update={"duration_s": spec["duration_s"]})
    ctrl = load("controller", spec.get("controller") or scn.controller)
    kind = spec.get("controller_kind", "nmpc")
    cascade = load("cascade", spec.get("cascade_config", "cascade.yaml")) if kind == "px4-cascade" else None
    flights = spec["flights"]
    res = fly_branches(scn, ctrl, estimator=spec["estimator"], anomaly=spec.get("anomaly", "none"),
                       seed=spec["seed"], schedules=[_fault_of(f, spec.get("t_fault", 5.0)) for f in flights],
                       controller_kind=kind, cascade=cascade, plant=spec.get("plant"))
    return [_kept(r, f) for r, f in zip(res, flights)]


def flight_task(spec: dict) -> dict:
    """One flight from a picklable spec (runs in a worker process)."""
    base, flight = _split(spec)
    return flights_task(dict(base, flights=[flight]))[0]


def run_flights(specs: list[dict], *, workers=None, scheduler=None, progress=True, desc="flights",
                per_task: int = PER_TASK) -> list[dict]:
    """:func:`flight_task` of every spec, in their order, the same results: flights that differ only
    in their fault go in tasks of up to ``per_task`` whose shared part before the fault is flown
    once (a Fig. 3 sweep's 71 levels share their first 5 s). A group's flights are dealt to its
    tasks in turn, so each task mixes low and high levels and the tasks cost about the same."""
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(specs):
        groups.setdefault(tuple(repr(s.get(k)) for k in FLIGHT_KEYS), []).append(i)
    tasks, index = [], []
    for idx in groups.values():
        parts = -(-len(idx) // per_task)
        for c in range(parts):
            part = idx[c::parts]
            tasks.append(dict(_split(specs[part[0]])[0], flights=[_split(specs[i])[1] for i in part]))
            index.append(part)
    out = run_tasks(flights_task, tasks, workers=workers, scheduler=scheduler, progress=progress, desc=desc)
    results: list = [None] * len(specs)
    for part, rs in zip(index, out):
        for i, r in zip(part, rs):
            results[i] = r
    return results


# ----------------------------------------------------------------------------- the rule
RULE = (f"max_tolerated: largest level such that at it and every lower level, in every trial, "
        f"|roll|,|pitch| < 90 deg throughout and mean position error over the last 5 s <= {RECOVERY_M} m")


def recovered(flipped, final_error) -> np.ndarray:
    """Per flight: never flipped and mean position error over the last 5 s <= RECOVERY_M (a NaN
    error, a flight that recorded nothing, is not recovered)."""
    fe = np.asarray(final_error, float)
    with np.errstate(invalid="ignore"):
        return ~np.asarray(flipped, bool) & (fe <= RECOVERY_M)


def max_tolerated(levels, ok) -> float | None:
    """The Fig. 3 rule: the largest level such that at it and at every lower level every trial
    recovered. ``ok`` is levels x trials (bool, :func:`recovered`), in the order of ``levels``
    (which need not be sorted); None if the lowest level already failed."""
    lv = np.asarray(levels, float)
    ok = np.asarray(ok, bool)
    if ok.ndim != 2 or ok.shape[0] != lv.size:
        raise ValueError(f"ok must be levels x trials ({lv.size} x T), got shape {ok.shape}")
    order = np.argsort(lv, kind="stable")
    passed = ok[order].all(axis=1)
    best = None
    for i, good in zip(order, passed):
        if not good:
            break
        best = levels[i]
    return best


# ----------------------------------------------------------------------------- Fig. 3
def fault_sweep(out: str | Path, levels=None, trials: int = 5, estimators=("ekf", "aekf"),
                scenario: str = "fault_sweep", controller: str | None = None, workers=None,
                scheduler=None, progress=True, duration_s: float | None = None, plant: str | None = None) -> dict:
    """Symmetric fault on all motors at 5 s, 25 s lemniscate, ``trials`` noise seeds per level, on
    ``plant`` (default: the scenario's ``plant.preset``)."""
    plant = plant_of(scenario, plant)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    levels = [round(v, 4) for v in (levels if levels is not None else np.arange(0, 0.705, 0.01))]
    specs = []
    for e in estimators:
        for lv in levels:
            for tr in range(trials):
                keep_traj = tr == 0 and any(abs(lv - L) < 1e-9 for L in TRAJ_LEVELS)
                specs.append({"scenario": scenario, "controller": controller, "estimator": e, "level": lv,
                              "seed": 1000 + tr, "stride": 5 if keep_traj else 0, "keep": ("x", "ref"),
                              "duration_s": duration_s, "plant": plant})
    t0 = time.perf_counter()
    res = run_flights(specs, workers=workers, scheduler=scheduler, progress=progress, desc="fault sweep")
    wall = time.perf_counter() - t0
    E, L, T = len(estimators), len(levels), trials
    rmse = np.full((E, L, T), np.nan)
    flipped = np.zeros((E, L, T), bool)
    final_err = np.full((E, L, T), np.nan)
    arrays: dict[str, np.ndarray] = {}
    for spec, r in zip(specs, res):
        e, lv, tr = estimators.index(spec["estimator"]), levels.index(spec["level"]), spec["seed"] - 1000
        s = r["summary"]
        rmse[e, lv, tr] = s["rmse_xyz_m"]
        flipped[e, lv, tr] = s["crashed"]
        final_err[e, lv, tr] = s["final_error_m"]
        if "x" in r:
            arrays[f"traj_{spec['estimator']}_{spec['level']:.2f}"] = r["x"][:, POS_IDX]
            arrays[f"ref_{spec['estimator']}_{spec['level']:.2f}"] = r["ref"][:, 1:]
    ok = recovered(flipped, final_err)
    summary = {"kind": "fault-sweep", "plant": plant, "levels": levels, "trials": trials, "estimators": list(estimators),
               "rule": RULE, "wall_s": wall, "flights": len(specs),
               "flights_per_minute": len(specs) / wall * 60}
    for e, name in enumerate(estimators):
        max_tol = max_tolerated(levels, ok[e])
        with np.errstate(invalid="ignore"):
            summary[name] = {"rmse_mean": finite_or_none(np.nanmean(rmse[e], axis=1)),
                             "rmse_std": finite_or_none(np.nanstd(rmse[e], axis=1)),
                             "max_tolerated": max_tol,
                             "flipped_trials": [int(v) for v in flipped[e].sum(axis=1)],
                             "recovered_trials": [int(v) for v in ok[e].sum(axis=1)]}
    np.savez_compressed(out / "arrays.npz", levels=np.array(levels), rmse=rmse, flipped=flipped,
                        final_error=final_err, estimators=np.array(estimators), **arrays)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    record_config(out, scenario, controller, estimators, plant, levels=levels, trials=trials, duration_s=duration_s)
    plot_fault_sweep(out)
    return summary


def plant_of(scenario: str, plant: str | None) -> str:
    """The plant a campaign flies: ``plant``, else the scenario's ``plant.preset``."""
    return resolve_plant(plant, load("scenario", scenario).plant)


def record_config(out: Path, scenario: str, controller: str | None, estimators, plant: str, **extra) -> None:
    """Write the exact configuration a campaign ran with (``config.json``)."""
    scn = load("scenario", scenario)
    cfg = {"scenario": dump(scn), "plant": plant,
           "controller": dump(load("controller", controller or scn.controller)),
           "vehicle": dump(controller_vehicle(plant, load("vehicle", scn.vehicle))),
           "estimators": {e: dump(load("estimator", kind=e)) for e in estimators}, **extra}
    (out / "config.json").write_text(json.dumps(cfg, indent=2))


def finite_or_none(a) -> list:
    return [None if not np.isfinite(v) else float(v) for v in a]


@register("fault-sweep")
def plot_fault_sweep(d: str | Path) -> list[Path]:
    plt = pyplot()
    d = Path(d)
    z = np.load(d / "arrays.npz")
    levels, rmse, ests = z["levels"], z["rmse"], [str(e) for e in z["estimators"]]
    fig, ax = plt.subplots(figsize=(6, 4))
    for e, name in enumerate(ests):
        m, s = np.nanmean(rmse[e], axis=1), np.nanstd(rmse[e], axis=1)
        ax.plot(levels, m, label=f"{name.upper()}-based MPC")
        ax.fill_between(levels, m - s, m + s, alpha=0.25)
    ax.set_xlabel("symmetric fault level theta")
    ax.set_ylabel("position RMSE [m] (eq. 14)")
    plant = _plant_of_result(d)
    if plant:
        ax.set_title(f"plant: {plant}", fontsize=9)
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    p1 = d / "fig3_rmse.png"
    fig.savefig(p1, dpi=110)
    plt.close(fig)
    keys = sorted(k for k in z.files if k.startswith("traj_"))
    p2 = d / "fig3_trajectories.png"
    if keys:
        n = len(keys)
        cols = min(4, n)
        rows = math.ceil(n / cols)
        fig = plt.figure(figsize=(3.2 * cols, 3.0 * rows))
        for i, k in enumerate(keys):
            ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
            r = z[k.replace("traj_", "ref_")]
            x = z[k]
            ax.plot(r[:, 0], r[:, 1], r[:, 2], "k--", lw=0.8)
            ax.plot(x[:, 0], x[:, 1], x[:, 2], lw=1.2)
            _, est, lv = k.split("_")
            ax.set_title(f"{est.upper()}  theta = {lv}", fontsize=9)
            ax.tick_params(labelsize=6)
        fig.tight_layout()
        fig.savefig(p2, dpi=110)
        plt.close(fig)
    return [p1, p2]


# ----------------------------------------------------------------------------- Fig. 4
def asymmetric(out: str | Path, trials: int = 5, scenario: str = "asymmetric", controller: str | None = None,
               estimator: str = "aekf", workers=None, scheduler=None, progress=True,
               duration_s: float | None = None, plant: str | None = None) -> dict:
    """The eq. (15) fault schedule over 100 s; each motor's estimate against the truth."""
    plant = plant_of(scenario, plant)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    specs = [{"scenario": scenario, "controller": controller, "estimator": estimator, "seed": 2000 + tr,
              "stride": 1, "keep": ("t", "theta", "theta_hat"), "duration_s": duration_s, "plant": plant}
             for tr in range(trials)]
    t0 = time.perf_counter()
    res = run_tasks(flight_task, specs, workers=workers, scheduler=scheduler, progress=progress,
                    desc="asymmetric")
    wall = time.perf_counter() - t0
    n = min(len(r["t"]) for r in res)
    t = res[0]["t"][:n]
    theta = res[0]["theta"][:n]
    est = np.stack([r["theta_hat"][:n] for r in res])  # trials x time x motors
    scn = load("scenario", scenario)
    changes = [s.t_s for s in scn.actuator_faults if s.t_s < t[-1]]
    conv_mean = convergence(t, est.mean(axis=0), theta, changes)
    per_trial = [convergence(t, e, theta, changes) for e in est]
    worst = [[None if any(p[c][i] is None for p in per_trial) else max(p[c][i] for p in per_trial)
              for i in range(theta.shape[1])] for c in range(len(changes))]
    settled = settled_error(t, est, theta, changes, float(t[-1]))
    summary = {"kind": "asymmetric", "plant": plant, "trials": trials, "changes_s": changes, "tolerance": SETTLE_TOL,
               "convergence_s": conv_mean, "convergence_s_worst_trial": worst,
               "max_abs_error_settled": max(settled), "max_abs_error_settled_per_segment": settled,
               "crashed_trials": int(sum(r["summary"]["crashed"] for r in res)),
               "rmse_xyz_m": [r["summary"]["rmse_xyz_m"] for r in res], "wall_s": wall,
               "rule": "convergence_s[change][motor]: time from the change until |estimate - truth| <= "
                       f"{SETTLE_TOL} and stays so until the next change (null: never), computed on the "
                       "mean over trials (paper Fig. 4 plots the mean); the worst single trial beside it. "
                       "max_abs_error_settled: largest |error| of any trial over the last 5 s of each "
                       "fault segment."}
    np.savez_compressed(out / "arrays.npz", t=t, theta=theta, theta_hat=est, changes=np.array(changes))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    record_config(out, scenario, controller, [estimator], plant, trials=trials, duration_s=duration_s)
    plot_asymmetric(out)
    return summary


def convergence(t, est, truth, changes, tol: float = SETTLE_TOL) -> list[list[float | None]]:
    """For each change and motor: seconds until the error enters and stays within tol."""
    out = []
    bounds = list(changes) + [float(t[-1]) + 1e-9]
    for c in range(len(changes)):
        seg = (t >= bounds[c]) & (t < bounds[c + 1])
        ts = t[seg]
        row = []
        for i in range(truth.shape[1]):
            bad = np.abs(est[seg, i] - truth[seg, i]) > tol
            if not bad.any():
                row.append(0.0)
            elif bad[-1]:
                row.append(None)
            else:
                last_bad = np.flatnonzero(bad)[-1]
                row.append(float(ts[last_bad + 1] - bounds[c]))
        out.append(row)
    return out


def settled_error(t, est, truth, changes, t_end: float, window: float = 5.0) -> list[float]:
    """Per fault segment: the largest |error| of any trial and motor over the last ``window`` s."""
    bounds = list(changes) + [t_end + 1e-9]
    res = []
    for c in range(len(changes)):
        seg = (t >= bounds[c + 1] - window) & (t < bounds[c + 1])
        res.append(float(np.max(np.abs(est[:, seg] - truth[None, seg]))))
    return res


def _plant_of_result(d: Path) -> str | None:
    """The plant a saved campaign flew (its summary.json), None for older results."""
    try:
        return json.loads((Path(d) / "summary.json").read_text()).get("plant")
    except (OSError, ValueError):
        return None


@register("asymmetric")
def plot_asymmetric(d: str | Path) -> list[Path]:
    plt = pyplot()
    d = Path(d)
    z = np.load(d / "arrays.npz")
    t, theta, est = z["t"], z["theta"], z["theta_hat"]
    m, s = est.mean(axis=0), est.std(axis=0)
    fig, axs = plt.subplots(6, 1, sharex=True, figsize=(7, 9))
    for i, ax in enumerate(axs):
        ax.plot(t, theta[:, i], "k--", lw=1, label="true")
        ax.plot(t, m[:, i], "C0", lw=1, label="estimated (mean)")
        ax.fill_between(t, m[:, i] - s[:, i], m[:, i] + s[:, i], color="C0", alpha=0.3)
        ax.set_ylabel(f"theta {i + 1}")
        ax.set_ylim(-0.05, 0.35)
        ax.grid(alpha=0.3)
    axs[0].legend(ncol=2, fontsize=8)
    plant = _plant_of_result(d)
    if plant:
        axs[0].set_title(f"plant: {plant}", fontsize=9)
    axs[-1].set_xlabel("time [s]")
    fig.tight_layout()
    p = d / "fig4_fault_estimates.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return [p]

