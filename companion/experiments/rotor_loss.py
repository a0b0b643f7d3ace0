"""A whole rotor stops: detection, isolation, flight on the rotors left, and the landing.

Each flight hovers at 2 m (``configs/scenarios/motor_sweep_hover.yaml``) or flies the 25 s
lemniscate (the Fig. 3 scenario) with nominal sensor noise; at ``t_fault`` (5 s) one rotor, or with
``pairs`` an opposite pair (1+2, 3+4, 5+6), stops: its thrust is zero from then on. The companion's
pipeline is the live one (AEKF behind the ESN detector by default, the onset isolator, the NMPC):
once it declares a rotor lost it flies on the rest with yaw given up and holds the position it
estimated at the detection (:class:`companion.core.pipeline.RotorLossPolicy`); the landing is
commanded ``land_after_s`` after the detection (or after the fault, if nothing was detected) and
the motors are cut at touchdown (on the ground after the landing command), as an autopilot's
land detector would.

Per flight (``summary.json``): detection time (first declaration after the fault, minus
``t_fault``), isolation correct (the declared rotors are exactly the stopped ones), false
declarations (any before the fault, or of a healthy rotor), survived (never past 90 deg of roll or
pitch), the largest position error from the held point from 3 s after the fault to the landing
command, the steady yaw rate (mean over the last 2 s before the landing command), the largest yaw
excursion from the fault to the landing command, the touchdown speed and tilt, landed upright
(touchdown below 1 m/s and under 30 deg of tilt). With ``healthy_s`` it also flies that many
seconds of healthy flights (seeds after the faulted ones) and counts every declaration: the
false-alarm rate.

Plants (:mod:`sim_bridge.plants`): ``paper`` (the controller's own equations,
:mod:`sim_bridge.physics`), ``matched`` (the rotor-level rigid body as the controller believes it)
or ``realistic`` (with drag, motor lag, wind, model error and sensor delay the controller does not
know of, ``configs/plants/realistic.yaml``); on a rotor-level plant the estimator is the
offset-free one (:func:`companion.assemble.offset_free`).
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from companion.assemble import detector_for, estimator_for
from companion.base.config import FaultStep, dump, load
from companion.core.model import NX, PHI, POS_IDX, PSI, PSID, PX, PY, PZ, THETA, VZ, Model
from companion.core.nmpc import NMPC
from companion.core.pipeline import FTCPipeline, RotorLossPolicy
from companion.core.trajectories import make_trajectory
from companion.experiments.execution import run_tasks
from companion.experiments.figures import pyplot, register
from companion.experiments.flight import FLIP_RAD, initial_state
from companion.experiments.motor_sweep import (N_MOTORS, REFERENCES, check_reference, check_rotor_numbers, check_trials,
                                               groups_of)
from sim_bridge.plant.faults import FaultSchedule
from sim_bridge.plants import controller_vehicle, make_plant, plant_names

SEED0 = 2000
UPRIGHT_DEG = 30.0
TOUCHDOWN_MPS = 1.0
HOLD_AFTER_S = 3.0  # position held from this long after the fault
LAND_BELOW_M = 0.15  # the landing reference ends this far under the ground, as the live companion's does


def fly_rotor_loss(spec: dict) -> dict:
    """One flight from a picklable spec: ``reference``, ``plant``, ``rotors`` (1-based, may be
    empty: a healthy flight), ``seed``, ``t_fault``, ``land_after_s``, ``estimator``, ``anomaly``,
    ``duration_s`` (None: the scenario's, at least until the touchdown), ``keep`` (record arrays)."""
    scn = load("scenario", REFERENCES[spec["reference"]])
    plant_name = spec.get("plant", "paper")
    vehicle = controller_vehicle(plant_name, load("vehicle", scn.vehicle))
    ctrl = load("controller", scn.controller)
    model = Model.from_config(vehicle)
    traj = make_trajectory(scn.reference)
    x0 = initial_state(scn, traj)
    t_fault = float(spec.get("t_fault", 5.0))
    rotors = [int(r) for r in spec.get("rotors", ())]
    theta = np.zeros(vehicle.n_motors)
    theta[[r - 1 for r in rotors]] = 1.0
    steps = [FaultStep(t_s=t_fault, theta=list(theta))] if rotors else []
    plant = make_plant(plant_name, vehicle, scn.plant, FaultSchedule(steps, vehicle.n_motors), seed=int(spec["seed"]),
                       x0=x0, sensor_faults=scn.sensor_faults)
    est, est_cfg = estimator_for(spec.get("estimator", "aekf"), model, plant=plant_name)
    land_after = float(spec.get("land_after_s", 5.0))
    pipe = FTCPipeline(model, NMPC(model, ctrl), traj, est, detector_for(spec.get("anomaly", "esn")),
                       r_nominal=np.array(est_cfg.r_diag),
                       rotor_loss=RotorLossPolicy(hold=True, land_after_s=land_after, z_ground=-LAND_BELOW_M))
    pipe.reset(x0)
    dt = model.dt
    duration = float(spec.get("duration_s") or scn.duration_s)
    # with a fault: to the touchdown (at most 4 s down from 2 m at 0.5 m/s) and a second on the ground
    t_max = max(duration, t_fault + land_after + 8.0) if rotors else duration
    n = int(round(t_max / dt))
    nm = vehicle.n_motors
    rec = {"t": np.full(n, np.nan), "x": np.full((n, NX), np.nan), "u": np.full((n, nm), np.nan),
           "theta_hat": np.full((n, nm), np.nan), "lost": np.zeros((n, nm), bool), "ref": np.full((n, 4), np.nan)}
    flipped = False
    t_land_cmd = None
    touchdown = None  # (t, vertical speed, tilt deg)
    cut = False
    k_end = n
    wall0 = time.perf_counter()
    for k in range(n):
        t = k * dt
        if t_land_cmd is None and rotors and not pipe.lost.any() and t >= t_fault + land_after:
            # nothing declared: command the landing anyway (the autopilot's or the pilot's)
            pipe.hold(t)
            pipe.land(t)
        tl = getattr(pipe.trajectory, "t_land", None)
        if tl is not None and t_land_cmd is None:
            t_land_cmd = tl
        y = plant.measure()
        if cut:
            u = np.full(nm, model.u_min)
        else:
            out = pipe.step(t, y, budget_ms=math.inf, vz=getattr(plant, "vz_measured", None))  # no wall-clock guard: a pure function of the seed
            u = out.u
        s = plant.state
        rec["t"][k] = t
        rec["x"][k] = s
        rec["u"][k] = u
        rec["theta_hat"][k] = pipe.theta_hat
        rec["lost"][k] = pipe.lost
        rec["ref"][k] = pipe.trajectory.sample(t)
        zd_before = float(s[VZ])
        plant.step(u, dt)
        s = plant.state
        if not np.all(np.isfinite(s)) or abs(s[PHI]) > FLIP_RAD or abs(s[THETA]) > FLIP_RAD:
            flipped = True
            k_end = k + 1
            break
        if t_land_cmd is not None and t >= t_land_cmd and touchdown is None and plant.on_ground:
            touchdown = (t + dt, -zd_before, float(np.degrees(max(abs(s[PHI]), abs(s[THETA])))))  # speed as it met the ground
            cut = True
        if touchdown is not None and t >= touchdown[0] + 1.0:
            k_end = k + 1
            break
    a = {key: v[:k_end] for key, v in rec.items()}
    losses = [(float(tt), int(m) + 1) for tt, m in pipe.rotor_losses]
    summary = _summarize(a, rotors, t_fault, losses, flipped, touchdown, t_land_cmd, plant)
    summary.update(reference=spec["reference"], plant=plant_name, seed=int(spec["seed"]),
                   rotors=rotors, estimator=spec.get("estimator", "aekf"), anomaly=spec.get("anomaly", "esn"),
                   n_isolations=len(pipe.isolations), multistarts=pipe.multistarts, wall_s=time.perf_counter() - wall0,
                   drop_triggers=[round(float(tt), 3) for tt in pipe.excite.drop_times],
                   fault_changes=[round(float(tt), 3) for tt in pipe.excite.change_times],
                   duration_s=float(a["t"][-1] + dt) if len(a["t"]) else 0.0)
    out = {"summary": summary}
    if spec.get("keep"):
        stride = int(spec.get("stride", 1))
        out["arrays"] = {key: v[::stride] for key, v in a.items()}
    return out


def _summarize(a, rotors, t_fault, losses, flipped, touchdown, t_land_cmd, plant) -> dict:
    t, x = a["t"], a["x"]
    after = [(tt, m) for tt, m in losses if tt >= t_fault]
    before = [(tt, m) for tt, m in losses if tt < t_fault]
    declared = sorted({m for _, m in losses})
    s = {"declarations": losses,
         "false_declarations": len(before) + len([m for _, m in after if m not in rotors]),
         "detected": bool(after) if rotors else False,
         "detection_s": (after[0][0] - t_fault) if (after and rotors) else None,
         "isolation_correct": (declared == sorted(rotors)) if rotors else (not declared),
         "survived": not flipped,
         "max_tilt_deg": float(np.degrees(np.nanmax(np.abs(x[:, [PHI, THETA]])))) if len(t) else math.nan}
    t_end_hold = t_land_cmd if t_land_cmd is not None else (t[-1] if len(t) else 0.0)
    hold = (t >= t_fault + HOLD_AFTER_S) & (t < t_end_hold)
    err = np.linalg.norm(x[:, POS_IDX] - a["ref"][:, 1:], axis=1)
    s["max_hold_error_m"] = float(err[hold].max()) if hold.any() else None
    steady = (t >= t_end_hold - 2.0) & (t < t_end_hold) & (t >= t_fault)
    s["steady_yaw_rate_radps"] = float(np.mean(x[steady, PSID])) if steady.any() else None
    k0 = int(np.searchsorted(t, t_fault))
    span = (t >= t_fault) & (t < t_end_hold)
    s["max_yaw_excursion_rad"] = float(np.max(np.abs(x[span, PSI] - x[min(k0, len(t) - 1), PSI]))) if span.any() else None
    if not rotors:
        e = err[t >= 2.0]
        s["rmse_m"] = float(np.sqrt(np.mean(e ** 2))) if e.size else None
    s["landing_commanded_s"] = t_land_cmd
    if touchdown is not None:
        s["touchdown_s"], s["touchdown_speed_mps"], s["touchdown_tilt_deg"] = touchdown
        s["landed_upright"] = bool(not flipped and touchdown[1] < TOUCHDOWN_MPS and touchdown[2] < UPRIGHT_DEG)
    else:
        s["touchdown_s"] = s["touchdown_speed_mps"] = s["touchdown_tilt_deg"] = None
        s["landed_upright"] = False
    return s


def validate_args(rotors, trials, reference, plant, healthy_s, n_motors: int = N_MOTORS) -> None:
    check_rotor_numbers(rotors, "--rotors", "rotor", n_motors)
    check_trials(trials)
    check_reference(reference)
    if plant not in plant_names() and not Path(str(plant)).is_file():
        raise ValueError(f"--plant: unknown plant {plant!r} (expected {', '.join(plant_names())} or a preset file)")
    if not (isinstance(healthy_s, (int, float)) and math.isfinite(healthy_s) and healthy_s >= 0):
        raise ValueError(f"--healthy: seconds of healthy flight must be >= 0, got {healthy_s!r}")


def rotor_loss(out, rotors=(1, 2, 3, 4, 5, 6), pairs: bool = False, reference: str = "hover",
               plant: str = "paper", trials: int = 3, healthy_s: float = 0.0, estimator: str = "aekf",
               anomaly: str = "esn", land_after_s: float = 5.0, workers=None, scheduler=None,
               progress: bool = True, plots: bool = True) -> dict:
    """The rotor-loss campaign; writes ``summary.json`` (per flight and aggregated) and the figures."""
    validate_args(rotors, trials, reference, plant, healthy_s)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    groups = groups_of(rotors, pairs)
    base = {"reference": reference, "plant": plant, "estimator": estimator, "anomaly": anomaly,
            "land_after_s": land_after_s, "t_fault": 5.0}
    specs = [dict(base, rotors=list(g), seed=SEED0 + tr, keep=(tr == 0), stride=2) for g in groups
             for tr in range(trials)]
    n_healthy = 0
    if healthy_s > 0:
        dur = load("scenario", REFERENCES[reference]).duration_s
        n_healthy = int(math.ceil(healthy_s / dur))
        specs += [dict(base, rotors=[], seed=SEED0 + 100 + i, keep=(i == 0), stride=2) for i in range(n_healthy)]
    t0 = time.perf_counter()
    results = run_tasks(fly_rotor_loss, specs, workers=workers, scheduler=scheduler, progress=progress,
                        desc="rotor-loss flights")
    flights = [r["summary"] for r in results]
    summary = {"kind": "rotor-loss", "config": dict(base, rotors=list(rotors), pairs=pairs, trials=trials, healthy_s=healthy_s,
                              controller=dump(load("controller", load("scenario", REFERENCES[reference]).controller))),
               "flights": flights, "aggregate": aggregate(flights), "wall_s": time.perf_counter() - t0}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    arrays = {}
    for spec, r in zip(specs, results):
        if "arrays" in r:
            tag = "healthy" if not spec["rotors"] else "+".join(map(str, spec["rotors"]))
            for key, v in r["arrays"].items():
                arrays[f"{tag}/{key}"] = v
    np.savez_compressed(out / "arrays.npz", **arrays)
    if plots:
        plot(out)
    return summary


def aggregate(flights: list[dict]) -> dict:
    """Per group (``1`` .. ``6``, ``1+2``, ...) and over all single rotors: the targets' figures."""
    def stats(fl):
        det = [f["detection_s"] for f in fl if f["detection_s"] is not None]
        hold = [f["max_hold_error_m"] for f in fl if f["max_hold_error_m"] is not None]
        yaw = [abs(f["steady_yaw_rate_radps"]) for f in fl if f["steady_yaw_rate_radps"] is not None]
        exc = [f["max_yaw_excursion_rad"] for f in fl if f["max_yaw_excursion_rad"] is not None]
        td = [f["touchdown_speed_mps"] for f in fl if f["touchdown_speed_mps"] is not None]
        return {"flights": len(fl), "survived": sum(f["survived"] for f in fl),
                "detected": sum(f["detected"] for f in fl),
                "isolation_correct": sum(f["isolation_correct"] for f in fl),
                "false_declarations": sum(f["false_declarations"] for f in fl),
                "landed_upright": sum(f["landed_upright"] for f in fl),
                "detection_median_s": float(np.median(det)) if det else None,
                "detection_worst_s": float(np.max(det)) if det else None,
                "max_hold_error_m": float(np.max(hold)) if hold else None,
                "max_abs_steady_yaw_rate_radps": float(np.max(yaw)) if yaw else None,
                "max_yaw_excursion_rad": float(np.max(exc)) if exc else None,
                "max_touchdown_speed_mps": float(np.max(td)) if td else None}

    groups: dict[str, list] = {}
    for f in flights:
        groups.setdefault("+".join(map(str, f["rotors"])) or "healthy", []).append(f)
    agg = {g: stats(fl) for g, fl in groups.items()}
    singles = [f for f in flights if len(f["rotors"]) == 1]
    if singles:
        agg["single"] = stats(singles)
    healthy = groups.get("healthy", [])
    if healthy:
        agg["healthy"]["flight_s"] = float(sum(f["duration_s"] for f in healthy))
        # bursts the vertical-drop trigger started after the start-up (its own burst ends at 3 s):
        # on a healthy vehicle each is a false alarm of that trigger (it only excites, never declares)
        agg["healthy"]["drop_triggers_after_3s"] = int(sum(sum(t > 3.0 for t in f.get("drop_triggers", []))
                                                           for f in healthy))
        # changes of the faults the excitation saw (each one a covariance reset where the estimator
        # resets on change): on a healthy vehicle each is a false one
        agg["healthy"]["fault_changes"] = int(sum(len(f.get("fault_changes", [])) for f in healthy))
    return agg


@register("rotor-loss")
def plot(out) -> list[Path]:
    """Per recorded flight: trajectory, yaw rate, motor commands, detector output."""
    plt = pyplot()
    out = Path(out)
    data = np.load(out / "arrays.npz")
    tags = sorted({k.split("/")[0] for k in data.files})
    paths = []
    for tag in tags:
        t, x, u = data[f"{tag}/t"], data[f"{tag}/x"], data[f"{tag}/u"]
        th, ref = data[f"{tag}/theta_hat"], data[f"{tag}/ref"]
        lost = data[f"{tag}/lost"]
        fig, axs = plt.subplots(4, 1, sharex=True, figsize=(8, 9))
        for i, (k, name) in enumerate(((PX, "x"), (PY, "y"), (PZ, "z"))):
            axs[0].plot(t, x[:, k], label=name, color=f"C{i}")
            axs[0].plot(t, ref[:, i + 1], "--", color=f"C{i}", lw=0.8)
        axs[0].set_ylabel("position [m]")
        axs[0].legend(loc="upper right", ncol=3)
        axs[1].plot(t, x[:, PSID], label="yaw rate")
        axs[1].plot(t, x[:, PHI], lw=0.6, label="roll [rad]")
        axs[1].plot(t, x[:, THETA], lw=0.6, label="pitch [rad]")
        axs[1].set_ylabel("[rad/s], [rad]")
        axs[1].legend(loc="upper right", ncol=3)
        for i in range(u.shape[1]):
            axs[2].plot(t, u[:, i], lw=0.8, label=f"u{i + 1}")
        axs[2].set_ylabel("thrust command [N]")
        axs[2].legend(loc="upper right", ncol=6, fontsize=7)
        for i in range(th.shape[1]):
            axs[3].plot(t, th[:, i], lw=0.8, label=f"theta{i + 1}")
        det = np.flatnonzero(lost.any(axis=1))
        if det.size:
            for ax in axs:
                ax.axvline(t[det[0]], color="k", lw=0.6, ls=":")
        axs[3].set_ylabel("fault estimate")
        axs[3].set_xlabel("t [s]")
        axs[3].legend(loc="upper right", ncol=6, fontsize=7)
        fig.suptitle(f"rotor loss: {tag} (dotted: declared lost)")
        fig.tight_layout()
        p = out / f"rotor_loss_{tag.replace('+', '_')}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


__all__ = ["rotor_loss", "fly_rotor_loss", "aggregate", "plot", "validate_args"]
