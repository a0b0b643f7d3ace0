"""Single-motor (and opposite-pair) fault sweeps, for every controller and estimator asked for.

The fault that real vehicles have is one weak motor. For each motor (and, with ``pairs``, each
opposite pair 1+2, 3+4, 5+6 at the same theta) and each level, the vehicle flies the hover
(15 s at 2 m, ``configs/scenarios/motor_sweep_hover.yaml``) or the 25 s lemniscate (the Fig. 3
scenario) with nominal sensor noise, the loss of effectiveness starting at 5 s, ``trials`` noise
seeds (1000, 1001, ...; the same noise for every controller and estimator).

``max_tolerated`` is the Fig. 3 rule (:func:`companion.experiments.campaigns.max_tolerated`).
Controllers: ``nmpc`` (the preset) and ``px4-cascade`` (the PX4-style baseline: fault-unaware,
it flies on the estimator's *state* and ignores its fault estimate; with ``aekf`` that is the
state of a filter whose model follows the fault, the closest thing here to PX4's EKF2, which
fuses the IMU and is not biased by a weak motor; ``ekf`` gives it a filter that believes every
motor healthy). Estimators other than ``truth`` run behind the anomaly detector ``anomaly``
(ESN by default, as configured for the NMPC).

``arrays.npz`` and ``summary.json`` are written first; the figures are drawn from the arrays
(``companion plot DIR`` redraws them).
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from companion.base.config import dump, load
from companion.experiments.campaigns import (RULE, finite_or_none, record_config, max_tolerated, plant_of, recovered, run_flights)
from companion.experiments.controllers import CONTROLLER_KINDS
from companion.experiments.figures import pyplot, register

N_MOTORS = 6
OPPOSITE_PAIRS = ((1, 2), (3, 4), (5, 6))  # PX4 Hexa X: each pair sits on opposite arms
REFERENCES = {"hover": "motor_sweep_hover", "lemniscate": "fault_sweep"}
ESTIMATORS = ("truth", "ekf", "aekf")
DEFAULT_LEVELS = tuple(round(0.1 * i, 4) for i in range(10))  # 0.0 .. 0.9
SEED0 = 1000


def label(group: tuple[int, ...]) -> str:
    return "+".join(str(m) for m in group)


def check_rotor_numbers(values, flag: str, noun: str, n_motors: int = N_MOTORS) -> None:
    """Every one of ``values`` a rotor number 1..n_motors (PX4 order), none twice (``flag`` and
    ``noun`` name them in the message: ``--motors``, ``motor``)."""
    values = list(values)
    for m in values:
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not 1 <= m <= n_motors:
            raise ValueError(f"{flag}: {noun} {m!r} is out of range: {noun}s are numbered 1..{n_motors} (PX4 order)")
    if len(set(values)) != len(values):
        raise ValueError(f"{flag}: {noun} listed twice in {values}")


def check_trials(trials) -> None:
    if isinstance(trials, bool) or not isinstance(trials, (int, np.integer)) or trials < 1:
        raise ValueError(f"--trials: need at least one trial, got {trials!r}")


def check_reference(reference) -> None:
    if reference not in REFERENCES:
        raise ValueError(f"--reference: unknown reference {reference!r} (expected {', '.join(REFERENCES)})")


def validate_grid(motors, levels, trials, controllers, estimators, reference, n_motors: int = N_MOTORS) -> None:
    """Refuse a grid that cannot be flown, saying which argument and value is wrong."""
    motors = list(motors)
    if not motors:
        raise ValueError("--motors: give at least one motor")
    check_rotor_numbers(motors, "--motors", "motor", n_motors)
    levels = list(levels)
    if not levels:
        raise ValueError("--levels: give at least one level")
    for lv in levels:
        if not (isinstance(lv, (int, float)) and math.isfinite(lv) and 0.0 <= lv <= 1.0):
            raise ValueError(f"--levels: level {lv!r} is outside [0, 1] (loss of effectiveness of a motor)")
    if len(set(levels)) != len(levels):
        raise ValueError(f"--levels: level listed twice in {levels}")
    check_trials(trials)
    for c in controllers:
        if c not in CONTROLLER_KINDS:
            raise ValueError(f"--controllers: unknown controller {c!r} (expected {', '.join(CONTROLLER_KINDS)})")
    if not controllers:
        raise ValueError("--controllers: give at least one controller")
    for e in estimators:
        if e not in ESTIMATORS:
            raise ValueError(f"--estimators: unknown estimator {e!r} (expected {', '.join(ESTIMATORS)})")
    if not estimators:
        raise ValueError("--estimators: give at least one estimator")
    check_reference(reference)


def groups_of(motors, pairs: bool) -> list[tuple[int, ...]]:
    return [(int(m),) for m in motors] + (list(OPPOSITE_PAIRS) if pairs else [])


def make_specs(controllers, estimators, groups, levels, trials, scenario, controller, anomaly, duration_s,
               cascade_config="cascade.yaml", t_fault=5.0, plant: str | None = None) -> list[dict]:
    specs = []
    for c in controllers:
        for e in estimators:
            for g in groups:
                for lv in levels:
                    theta = [0.0] * N_MOTORS
                    for m in g:
                        theta[m - 1] = float(lv)
                    for tr in range(trials):
                        specs.append({"scenario": scenario, "controller": controller, "controller_kind": c,
                                      "cascade_config": cascade_config, "estimator": e,
                                      "anomaly": "none" if e == "truth" else anomaly, "theta": theta,
                                      "t_fault": t_fault, "seed": SEED0 + tr, "duration_s": duration_s,
                                      "group": label(g), "level": float(lv), "plant": plant})
    return specs


def collect(specs, results, controllers, estimators, groups, levels, trials) -> dict[str, np.ndarray]:
    """Arrays (controller x estimator x group x level x trial) from the flights' summaries."""
    shape = (len(controllers), len(estimators), len(groups), len(levels), trials)
    a = {k: np.full(shape, np.nan) for k in ("rmse", "final_error", "max_tilt_deg")}
    a["flipped"] = np.zeros(shape, bool)
    a["done"] = np.zeros(shape, bool)
    labels = [label(g) for g in groups]
    for spec, r in zip(specs, results):
        i = (controllers.index(spec["controller_kind"]), estimators.index(spec["estimator"]),
             labels.index(spec["group"]), levels.index(spec["level"]), spec["seed"] - SEED0)
        s = r["summary"]
        a["rmse"][i] = s["rmse_xyz_m"]
        a["final_error"][i] = s["final_error_m"]
        a["max_tilt_deg"][i] = s["max_tilt_deg"]
        a["flipped"][i] = s["crashed"]
        a["done"][i] = True
    if not a["done"].all():
        raise ValueError(f"{int((~a['done']).sum())} flights of the grid have no result")
    return a


def summarize(arrays: dict, controllers, estimators, groups, levels) -> dict:
    """Per controller, estimator and motor (or pair): max_tolerated and the statistics per level."""
    ok = recovered(arrays["flipped"], arrays["final_error"])
    res: dict = {}
    for ci, c in enumerate(controllers):
        res[c] = {}
        for ei, e in enumerate(estimators):
            res[c][e] = {}
            for gi, g in enumerate(groups):
                rm, fe = arrays["rmse"][ci, ei, gi], arrays["final_error"][ci, ei, gi]
                with np.errstate(invalid="ignore"):
                    res[c][e][label(g)] = {
                        "max_tolerated": max_tolerated(levels, ok[ci, ei, gi]),
                        "rmse_mean": finite_or_none(np.nanmean(rm, axis=1)),
                        "rmse_std": finite_or_none(np.nanstd(rm, axis=1)),
                        "final_error_mean": finite_or_none(np.nanmean(fe, axis=1)),
                        "max_tilt_deg_max": finite_or_none(np.nanmax(arrays["max_tilt_deg"][ci, ei, gi], axis=1)),
                        "flipped_trials": [int(v) for v in arrays["flipped"][ci, ei, gi].sum(axis=1)],
                        "recovered_trials": [int(v) for v in ok[ci, ei, gi].sum(axis=1)],
                    }
    return res


def motor_sweep(out: str | Path, motors=range(1, N_MOTORS + 1), pairs: bool = False, levels=None,
                trials: int = 3, reference: str = "hover", controllers=("nmpc", "px4-cascade"),
                estimators=("aekf",), anomaly: str = "esn", controller: str | None = None,
                cascade_config: str = "cascade.yaml", workers=None, scheduler=None, progress=True,
                duration_s: float | None = None, plant: str | None = None) -> dict:
    """Fly the grid (locally or on Dask) on ``plant`` (default: the scenario's ``plant.preset``),
    save arrays and summary, draw the figures."""
    motors = list(motors)
    levels = [round(float(v), 4) for v in (levels if levels is not None else DEFAULT_LEVELS)]
    controllers, estimators = list(controllers), list(estimators)
    validate_grid(motors, levels, trials, controllers, estimators, reference)
    if anomaly not in ("none", "esn", "lpf"):
        raise ValueError(f"--anomaly: unknown detector {anomaly!r} (expected none, esn, lpf)")
    levels = sorted(levels)
    cascade = load("cascade", cascade_config) if "px4-cascade" in controllers else None  # fail before flying
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    groups = groups_of(motors, pairs)
    scenario = REFERENCES[reference]
    plant = plant_of(scenario, plant)
    specs = make_specs(controllers, estimators, groups, levels, trials, scenario, controller, anomaly, duration_s,
                       cascade_config, plant=plant)
    t0 = time.perf_counter()
    results = run_flights(specs, workers=workers, scheduler=scheduler, progress=progress, desc="motor sweep")
    wall = time.perf_counter() - t0
    arrays = collect(specs, results, controllers, estimators, groups, levels, trials)
    labels = [label(g) for g in groups]
    summary = {"kind": "motor-sweep", "plant": plant, "reference": reference, "scenario": scenario, "levels": levels,
               "trials": trials, "seeds": [SEED0 + t for t in range(trials)], "controllers": controllers,
               "estimators": estimators, "groups": labels, "anomaly": anomaly, "fault_start_s": 5.0,
               "rule": RULE, "results": summarize(arrays, controllers, estimators, groups, levels),
               "cascade_state": "the px4-cascade flies on the estimator's state and ignores its fault estimate",
               "wall_s": wall, "flights": len(specs), "flights_per_minute": len(specs) / wall * 60}
    np.savez_compressed(out / "arrays.npz", levels=np.array(levels), controllers=np.array(controllers),
                        estimators=np.array(estimators), groups=np.array(labels),
                        **{k: v for k, v in arrays.items() if k != "done"})
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    record_config(out, scenario, controller, estimators, plant, levels=levels, trials=trials, duration_s=duration_s,
                   motors=[int(m) for m in motors], pairs=pairs, controllers=controllers, anomaly=anomaly,
                   cascade=dump(cascade) if cascade is not None else None)
    plot_motor_sweep(out)
    return summary


# ----------------------------------------------------------------------------- figures
@register("motor-sweep")
def plot_motor_sweep(d: str | Path) -> list[Path]:
    """Heat maps (motor x level: mean error over the last 5 s over the trials, a flipped trial
    counted as 10 m; levels not tolerated crossed) and RMSE curves per motor."""
    from matplotlib.colors import LogNorm

    plt = pyplot()
    d = Path(d)
    with np.load(d / "arrays.npz") as z:
        a = {k: z[k] for k in z.files}
    levels = a["levels"]
    ctrls, ests, labels = [str(v) for v in a["controllers"]], [str(v) for v in a["estimators"]], [str(v) for v in a["groups"]]
    ok = recovered(a["flipped"], a["final_error"])
    panels = [(ci, ei) for ci in range(len(ctrls)) for ei in range(len(ests))]
    fig, axs = plt.subplots(len(panels), 1, squeeze=False,
                            figsize=(max(6.0, 1.5 + 0.6 * len(levels)), 0.6 + (0.9 + 0.35 * len(labels)) * len(panels)))
    norm = LogNorm(vmin=0.01, vmax=10.0)
    for ax, (ci, ei) in zip(axs[:, 0], panels):
        with np.errstate(invalid="ignore"):
            fe = np.nanmean(np.where(a["flipped"][ci, ei], 10.0, a["final_error"][ci, ei]), axis=2)
        im = ax.imshow(np.clip(np.nan_to_num(fe, nan=10.0), 0.01, 10.0), norm=norm, cmap="viridis_r",
                       aspect="auto")
        for gi in range(len(labels)):
            for li in range(len(levels)):
                if not ok[ci, ei, gi, li].all():
                    ax.text(li, gi, "x", ha="center", va="center", color="red", fontsize=10, fontweight="bold")
        ax.set_xticks(range(len(levels)), [f"{v:g}" for v in levels])
        ax.set_yticks(range(len(labels)), labels)
        ax.set_ylabel("motor")
        ax.set_title(f"{ctrls[ci]}, {ests[ei]}: mean error over the last 5 s [m] (a flip counts 10 m), "
                     "x: not tolerated", fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.04)
    axs[-1, 0].set_xlabel("loss of effectiveness theta")
    p1 = d / "motor_sweep_heatmap.png"
    fig.tight_layout()
    fig.savefig(p1, dpi=110)
    plt.close(fig)

    fig, axs = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.8), squeeze=False, sharey=True)
    for ax, (ci, ei) in zip(axs[0], panels):
        for gi, lab in enumerate(labels):
            with np.errstate(invalid="ignore"):
                m = np.nanmean(a["rmse"][ci, ei, gi], axis=1)
            (line,) = ax.plot(levels, m, marker="o", ms=3, lw=1, label=f"motor {lab}")
            bad = ~ok[ci, ei, gi].all(axis=1)
            ax.plot(levels[bad], m[bad], "x", color=line.get_color(), ms=8)
        ax.set_title(f"{ctrls[ci]}, {ests[ei]}", fontsize=9)
        ax.set_xlabel("loss of effectiveness theta")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axs[0, 0].set_ylabel("position RMSE [m] (x: not tolerated)")
    axs[0, -1].legend(fontsize=7)
    p2 = d / "motor_sweep_rmse.png"
    fig.tight_layout()
    fig.savefig(p2, dpi=110)
    plt.close(fig)
    return [p1, p2]
