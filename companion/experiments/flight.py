"""In-process closed-loop flight: a plant (``sim_bridge.plants``: ``paper``, ``matched``, ``realistic``)
+ the Algorithm 1 pipeline.

``fly`` returns arrays keyed by name and a summary; ``save_flight`` writes them (arrays first, so
``companion plot DIR`` can redraw the figures without flying again); ``plot_flight`` draws them
(the figures of result kind ``flight``).
"""
from __future__ import annotations

import copy
import csv
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.assemble import detector_for, estimator_for
from companion.base.config import NMPCConfig, ScenarioConfig, VehicleConfig, dump, load
from companion.core.cascade import CascadeConfig
from companion.core.model import MEAS_IDX, NX, NY, PHI, POS_IDX, PSI, PX, PY, PZ, STATE_NAMES, THETA, Model
from companion.core.pipeline import FTCPipeline
from companion.core.trajectories import make_trajectory
from companion.experiments.controllers import make_controller
from companion.experiments.figures import pyplot, register
from sim_bridge.plant.faults import FaultSchedule
from sim_bridge.plants import controller_vehicle, make_plant, resolve as resolve_plant

FLIP_RAD = math.pi / 2  # |roll| or |pitch| beyond 90 deg: the vehicle has flipped


@dataclass
class FlightResult:
    arrays: dict[str, np.ndarray]
    summary: dict
    config: dict


def initial_state(scn: ScenarioConfig, traj) -> np.ndarray:
    x0 = np.zeros(NX)
    ref0 = traj.sample(0.0)
    pos = scn.initial.position_m if scn.initial.position_m is not None else ref0[1:]
    x0[POS_IDX] = pos
    if scn.initial.on_ground:
        x0[PZ] = 0.0
    x0[PSI] = scn.initial.yaw_rad
    return x0


def fly(scn: ScenarioConfig, controller: NMPCConfig | None = None, vehicle: VehicleConfig | None = None,
        estimator: str = "truth", anomaly: str = "none", seed: int | None = None,
        faults: FaultSchedule | None = None, stop_on_flip: bool = True,
        wall_clock_budget: bool = False, controller_kind: str = "nmpc",
        cascade: CascadeConfig | None = None, plant: str | None = None) -> FlightResult:
    """Fly a scenario in simulated time.

    ``controller_kind`` is ``nmpc`` (the preset ``controller``) or ``px4-cascade`` (the PX4-style
    baseline with the gains ``cascade``, default configs/cascade.yaml; fault-unaware, it gets the
    estimator's state and ignores its fault estimate).

    By default the NMPC runs without its wall-clock time guard (bounded by ``max_eval`` only), so
    a flight is a pure function of its config and seed, whatever the machine's load; set
    ``wall_clock_budget`` to apply the controller's real-time budget as the live app does.

    ``plant`` (default: the scenario's ``plant.preset``) chooses what flies: ``paper`` (the
    controller's own equations) or a rotor-level preset; for a preset the controller's model is the
    preset's belief of the vehicle (``sim_bridge.plants.controller_vehicle``).
    """
    return fly_branches(scn, controller, vehicle, estimator, anomaly, seed, [faults], stop_on_flip,
                        wall_clock_budget, controller_kind, cascade, plant)[0]


def common_until(schedules: list[FaultSchedule]) -> float:
    """The time up to which every schedule gives the same faults (inf if they are the same
    throughout): the schedules are piecewise constant, so they agree until the first change time at
    which their values part."""
    first = schedules[0]
    if any(s.n != first.n or not np.array_equal(s.extra, first.extra) for s in schedules):
        return -math.inf
    for tau in sorted({float(t) for s in schedules for t in s.times}):
        if any(not np.array_equal(s(tau), first(tau)) for s in schedules[1:]):
            return tau
    return math.inf


def fly_branches(scn: ScenarioConfig, controller: NMPCConfig | None = None, vehicle: VehicleConfig | None = None,
                 estimator: str = "truth", anomaly: str = "none", seed: int | None = None,
                 schedules: list[FaultSchedule | None] | None = None, stop_on_flip: bool = True,
                 wall_clock_budget: bool = False, controller_kind: str = "nmpc",
                 cascade: CascadeConfig | None = None, plant: str | None = None) -> list[FlightResult]:
    """:func:`fly` once per fault schedule in ``schedules`` (None: the scenario's), the same
    flights bit for bit, with the part they share flown once: up to a step before the schedules
    first part (:func:`common_until`: a Fig. 3 sweep's levels share the 5 s before the fault), the
    plant and the pipeline are one, then each schedule flies on from a copy of them. Each flight's
    ``wall_s`` counts the shared part's time and its own."""
    plant_name = resolve_plant(plant, scn.plant)
    vehicle = controller_vehicle(plant_name, vehicle or load("vehicle", scn.vehicle))
    controller = controller or load("controller", scn.controller)
    seed = scn.seed if seed is None else seed
    model = Model.from_config(vehicle)
    traj = make_trajectory(scn.reference)
    x0 = initial_state(scn, traj)
    schedules = [s or FaultSchedule(scn.actuator_faults, vehicle.n_motors) for s in (schedules or [None])]
    plant = make_plant(plant_name, vehicle, scn.plant, schedules[0], seed=seed, x0=x0, sensor_faults=scn.sensor_faults)
    est, est_cfg = estimator_for(estimator, model, plant=plant_name)
    solver = make_controller(controller_kind, model, controller, cascade)
    pipe = FTCPipeline(model, solver, traj, est, detector_for(anomaly),
                       r_nominal=np.array(est_cfg.r_diag))
    pipe.reset(x0)
    dt = model.dt
    n = int(round(scn.duration_s / dt))
    loop = _Loop(plant, pipe, n, model.n_motors, budget=None if wall_clock_budget else math.inf,
                 stop_on_flip=stop_on_flip)
    # one whole step of margin before the schedules part (the plant keeps its own summed clock)
    t_part = common_until(schedules) - dt if len(schedules) > 1 else math.inf
    loop.run(lambda: max(loop.k * dt, plant.t) < t_part)
    cfg = {"scenario": dump(scn), "plant": plant_name, "controller_kind": controller_kind,
           "controller": dump(solver.cascade_cfg) if controller_kind == "px4-cascade" else dump(controller),
           "vehicle": dump(vehicle), "estimator": dump(est_cfg), "anomaly": anomaly, "seed": seed}
    results = []
    for i, faults in enumerate(schedules):
        branch = loop if i == len(schedules) - 1 else copy.deepcopy(loop)
        branch.plant.faults = faults
        branch.run(lambda: True)
        arrays = branch.arrays(traj)
        summary = summarize(arrays, branch.crashed, branch.wall, faults)
        summary.update(scenario=scn.name, plant=plant_name, estimator=estimator, anomaly=anomaly, seed=seed,
                       controller=solver.cfg.preset, controller_kind=controller_kind,
                       fallbacks=branch.pipe.n_fallback, multistarts=branch.pipe.multistarts,
                       fault_changes=[round(float(tt), 3) for tt in branch.pipe.excite.change_times])
        results.append(FlightResult(arrays, summary, cfg))
    return results


class _Loop:
    """A flight's closed loop between steps: the plant, the pipeline, what is recorded so far."""

    STATUS = {"converged": 0, "budget": 1, "failed": 2, "invalid_input": 3}

    def __init__(self, plant, pipe: FTCPipeline, n: int, nm: int, budget: float | None, stop_on_flip: bool):
        self.plant, self.pipe, self.n, self.budget, self.stop_on_flip = plant, pipe, n, budget, stop_on_flip
        self.rec = {k: np.full((n,) + s, np.nan) for k, s in [
            ("t", ()), ("x", (NX,)), ("x_hat", (NX,)), ("ref", (4,)), ("u", (nm,)), ("theta", (nm,)),
            ("theta_hat", (nm,)), ("y", (NY,)), ("flags", (NY,)), ("true_anomaly", (NY,)), ("solve_ms", ()),
            ("n_eval", ()), ("status", ())]}
        self.k = 0
        self.k_end = n
        self.crashed = False
        self.wall = 0.0

    def run(self, go) -> None:
        """Step while ``go()`` holds, to the end of the flight (or a flip, with ``stop_on_flip``)."""
        plant, pipe, rec, dt = self.plant, self.pipe, self.rec, self.pipe.model.dt
        wall0 = time.perf_counter()
        while self.k < self.k_end and go():
            k = self.k
            t = k * dt
            y = plant.measure()
            theta_eff = plant.theta_effective  # the loss relative to the controller's belief
            out = pipe.step(t, y, x_true=plant.state, theta_true=theta_eff, budget_ms=self.budget,
                            vz=getattr(plant, "vz_measured", None))
            rec["t"][k] = t
            rec["x"][k] = plant.state
            rec["x_hat"][k] = out.x_hat
            rec["u"][k] = out.u
            rec["theta"][k] = theta_eff
            rec["theta_hat"][k] = out.theta_hat
            rec["y"][k] = y
            rec["flags"][k] = out.flags
            rec["true_anomaly"][k] = plant.last_anomaly_mask
            rec["solve_ms"][k] = out.result.solve_ms
            rec["n_eval"][k] = out.result.n_eval
            rec["status"][k] = self.STATUS[out.result.status.value]
            plant.step(out.u, dt)
            self.k = k + 1
            s = plant.state
            if not np.all(np.isfinite(s)) or abs(s[PHI]) > FLIP_RAD or abs(s[THETA]) > FLIP_RAD:
                self.crashed = True
                if self.stop_on_flip:
                    self.k_end = self.k
        self.wall += time.perf_counter() - wall0

    def arrays(self, traj) -> dict[str, np.ndarray]:
        arrays = {k: v[:self.k_end] for k, v in self.rec.items()}
        arrays["ref"][:] = traj.sample(arrays["t"])  # the mission's reference, sampled after the flight at once
        return arrays


def summarize(a: dict, crashed: bool, wall: float, faults: FaultSchedule | None = None) -> dict:
    err = a["x"][:, POS_IDX] - a["ref"][:, 1:]
    dist = np.sqrt((err ** 2).sum(axis=1))
    t = a["t"]
    rmse = float(np.sqrt(np.mean((err ** 2).sum(axis=1)))) if len(t) else math.nan  # eq. (14)
    last = t >= (t[-1] - 5.0) if len(t) else np.zeros(0, bool)
    solve = a["solve_ms"]
    s = {
        "rmse_xyz_m": rmse,
        "duration_s": float(t[-1] + (t[1] - t[0])) if len(t) > 1 else 0.0,
        "crashed": bool(crashed),
        "max_tilt_deg": float(np.degrees(np.nanmax(np.abs(a["x"][:, [PHI, THETA]])))) if len(t) else math.nan,
        "final_error_m": float(np.mean(dist[last])) if len(t) else math.nan,
        "mean_error_after_2s_m": float(np.mean(dist[t >= 2.0])) if np.any(t >= 2.0) else math.nan,
        "solve_ms": {"median": float(np.median(solve)), "p99": float(np.percentile(solve, 99)),
                     "max": float(np.max(solve))},
        "wall_s": float(wall),
        "status_counts": {name: int(np.sum(a["status"] == code)) for name, code in _Loop.STATUS.items()},
    }
    th, th_hat = a["theta"], a["theta_hat"]
    s["fault_error"] = {"mean_abs": float(np.nanmean(np.abs(th_hat - th))),
                        "final_max_abs": float(np.nanmax(np.abs(th_hat[-1] - th[-1])))}
    return s


# ------------------------------------------------------------------------- saving
def save_flight(res: FlightResult, out: str | Path, plots: bool = True) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "arrays.npz", **res.arrays)
    (out / "summary.json").write_text(json.dumps(res.summary, indent=2))
    (out / "config.json").write_text(json.dumps(res.config, indent=2))
    write_csv(res.arrays, out / "flight.csv")
    if plots:
        plot_flight(out)
    return out


def write_csv(a: dict, path: Path) -> None:
    nm = a["u"].shape[1]
    head = (["t"] + list(STATE_NAMES) + [f"ref_{k}" for k in ("psi", "x", "y", "z")]
            + [f"u{i + 1}" for i in range(nm)] + [f"theta{i + 1}" for i in range(nm)]
            + [f"theta_hat{i + 1}" for i in range(nm)] + ["solve_ms", "status"])
    cols = np.column_stack([a["t"], a["x"], a["ref"], a["u"], a["theta"], a["theta_hat"], a["solve_ms"],
                            a["status"]])
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(head)
        for row in cols:
            w.writerow([f"{v:.6g}" for v in row])


# ------------------------------------------------------------------------- figures
@register("flight")
def plot_flight(d: str | Path) -> list[Path]:
    """3D trajectory against the reference, position errors, motor thrusts (and fault estimates)."""
    plt = pyplot()
    d = Path(d)
    with np.load(d / "arrays.npz") as z:
        a = {k: z[k] for k in z.files}
    t, x, ref, u = a["t"], a["x"], a["ref"], a["u"]
    paths = []
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(ref[:, 1], ref[:, 2], ref[:, 3], "k--", lw=1, label="reference")
    ax.plot(x[:, PX], x[:, PY], x[:, PZ], "C0", lw=1.5, label="flown")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend()
    paths.append(_save(plt, fig, d / "trajectory3d.png"))

    fig, axs = plt.subplots(3, 1, sharex=True, figsize=(7, 6))
    for i, (k, name) in enumerate(((PX, "x"), (PY, "y"), (PZ, "z"))):
        axs[i].plot(t, x[:, k] - ref[:, i + 1])
        axs[i].set_ylabel(f"{name} error [m]")
        axs[i].grid(alpha=0.3)
    axs[-1].set_xlabel("time [s]")
    paths.append(_save(plt, fig, d / "position_error.png"))

    fig, axs = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    for i in range(u.shape[1]):
        axs[0].plot(t, u[:, i], lw=0.8, label=f"F{i + 1}")
    axs[0].set_ylabel("thrust command [N]")
    axs[0].legend(ncol=6, fontsize=7)
    for i in range(u.shape[1]):
        axs[1].plot(t, a["theta"][:, i], f"C{i}--", lw=0.8)
        axs[1].plot(t, a["theta_hat"][:, i], f"C{i}", lw=0.8)
    axs[1].set_ylabel("fault: true (--), estimate")
    axs[1].set_xlabel("time [s]")
    paths.append(_save(plt, fig, d / "motors.png"))
    return paths


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = ["fly", "save_flight", "plot_flight", "FlightResult", "summarize", "MEAS_IDX"]
