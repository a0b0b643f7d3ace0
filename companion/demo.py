"""``companion demo``: the main demonstration (see README).

By default the real thing: ``sim-bridge`` in lockstep as a child process, the live companion
(:class:`companion.app.session.Companion`, the same code as ``companion run``) against it over UDP
loopback, the paper's lemniscate with the eq. (15) asymmetric motor faults (scenario
``asymmetric``, shortened with ``--duration``), takeoff from the ground, landing, disarm. The
summary takes the truth from the simulator's ground-truth CSV: position RMSE over the mission,
fault-estimate error, solve times. ``--in-process`` flies the old in-process loop instead.
The simulator child is killed on any exit (normal, error, SIGINT, SIGTERM).
"""
from __future__ import annotations

import argparse
import csv
import json
import signal
import sys
from pathlib import Path

from companion.base.config import load
import numpy as np


def register(sub) -> None:
    d = sub.add_parser("demo", help="fly the paper's lemniscate with the eq. (15) faults: companion vs sim-bridge over UDP")
    d.add_argument("--out", default="out/demo")
    d.add_argument("--scenario", default="asymmetric")
    d.add_argument("--duration", type=float, default=80.0,
                   help="mission length [s] (default 80: all three fault steps of eq. 15; the scenario has 100)")
    d.add_argument("--output", choices=["motors", "rates"], default="motors")
    d.add_argument("--plant", default="realistic",
                   help="what sim-bridge flies: realistic (default: drag, wind, mass and thrust error, motor lag, "
                        "sensor bias and delay), matched, paper (the controller's own equations) or a preset file")
    d.add_argument("--in-process", action="store_true", help="the in-process loop (no MAVLink), true state fed back")
    d.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    if args.in_process:
        return _in_process(args)
    return _live(args)


def _in_process(args) -> int:
    
    from companion.experiments.flight import fly, save_flight

    scn = load("scenario", "lemniscate")
    res = fly(scn, plant=args.plant)
    out = save_flight(res, Path(args.out))
    s = res.summary
    print(f"lemniscate {s['duration_s']:.0f} s, NMPC preset '{s['controller']}', true state fed back (in-process)")
    print(f"  position RMSE  {s['rmse_xyz_m']:.3f} m   crashed: {s['crashed']}")
    print(f"  solve time     median {s['solve_ms']['median']:.3f} ms, p99 {s['solve_ms']['p99']:.3f} ms")
    print(f"  wall time      {s['wall_s']:.2f} s")
    print(f"  plots          {out}/trajectory3d.png, position_error.png, motors.png")
    return 1 if s["crashed"] else 0


def _read_gt(path: Path) -> dict[str, np.ndarray]:
    with open(path) as f:
        r = csv.reader(f)
        head = next(r)
        rows = [row for row in r if len(row) == len(head)]
    cols = {}
    for i, k in enumerate(head):
        if k == "mode":
            continue
        cols[k] = np.array([float(row[i]) for row in rows])
    return cols


def truth_metrics(log: dict, gt: dict, first_setpoint_boot_ms: float, n_motors: int) -> dict:
    """Mission RMSE of the true position and fault-estimate error, the companion's log rows matched
    to the simulator's ground truth in time. In lockstep the plant steps once per setpoint from the
    companion's first one, so plant time = (time_boot_ms - boot time of that setpoint) / 1000."""
    from companion.app.logs import PHASE_CODES

    m = log["phase"] == PHASE_CODES["mission"]
    tp = (log["t_boot_ms"][m] - first_setpoint_boot_ms) / 1000.0
    true = {k: np.interp(tp, gt["t_s"], gt[k]) for k in ("x", "y", "z")}
    err = np.column_stack([true[k] - log[f"ref_{k}"][m] for k in ("x", "y", "z")])
    rmse = float(np.sqrt(np.mean((err ** 2).sum(axis=1))))
    # theta is piecewise constant: take the value in force (no interpolation across a step)
    idx = np.clip(np.searchsorted(gt["t_s"], tp, side="right") - 1, 0, len(gt["t_s"]) - 1)
    th_true = np.column_stack([gt[f"theta{i + 1}"][idx] for i in range(n_motors)])
    th_hat = np.column_stack([log[f"theta_hat{i + 1}"][m] for i in range(n_motors)])
    e = np.abs(th_hat - th_true)
    settled = np.ones(len(tp), bool)
    steps = np.flatnonzero(np.any(np.diff(th_true, axis=0) != 0, axis=1)) + 1
    for k in steps:  # leave 3 s after each fault step out of the "settled" error
        settled[k: k + 300] = False
    return {"rmse_true_m": rmse, "fault_error_mean_abs": float(np.nanmean(e)),
            "fault_error_settled_mean_abs": float(np.nanmean(e[settled])) if settled.any() else float("nan"),
            "fault_error_final_max_abs": float(np.nanmax(e[-1])), "theta_true_final": th_true[-1].tolist(),
            "theta_hat_final": th_hat[-1].tolist(), "fault_steps_at_mission_s": [float(tp[k] - tp[0]) for k in steps]}


def command_timing(log: dict, gt: dict, n_motors: int, tol_n: float = 1e-4, window_ms: float = 1000.0) -> dict:
    """When each command of the companion's log acted on the plant: the first ground-truth step
    whose motor commands equal the row's (within ``tol_n`` N), as its plant time minus the row's
    autopilot time. A flight whose commands act when they were planned has one lag for every row
    (the offset of the two clocks); a command that acts a step late has that lag + dt (in
    lockstep, a second setpoint for one state stepped the plant once more, and every later
    command acted a step late). A match is looked for within ``window_ms`` of the lag found last:
    a command that never acted (superseded before a step took it) can equal a later one (a steady
    hover repeats its commands to 0.1 mN), and taking that would skip every row between the two.
    Returns the rows with commands, how many were found, the most common lag [ms] and the fraction
    of found rows at it, and the largest distance from it [ms]."""
    U = np.column_stack([log[f"u{i + 1}"] for i in range(n_motors)])
    G = np.column_stack([gt[f"u{i + 1}_n"] for i in range(n_motors)])
    index: dict[tuple, list[int]] = {}
    for j, key in enumerate(map(tuple, np.round(G / 0.01).astype(np.int64).tolist())):
        index.setdefault(key, []).append(j)
    rows = np.flatnonzero(np.all(np.isfinite(U), axis=1))
    lags, j_prev = [], 0
    for k in rows:  # in order: a command acts at or after the step the one before it acted
        for j in index.get(tuple(np.round(U[k] / 0.01).astype(np.int64).tolist()), ()):
            lag = round(gt["t_s"][j] * 1000.0 - log["t_boot_ms"][k])
            if lags and lag > lags[-1] + window_ms:
                break
            if j >= j_prev and np.max(np.abs(G[j] - U[k])) < tol_n:
                lags.append(lag)
                j_prev = j
                break
    if not lags:
        return {"rows": int(rows.size), "found": 0}
    vals, counts = np.unique(lags, return_counts=True)
    mode = int(vals[np.argmax(counts)])
    return {"rows": int(rows.size), "found": len(lags), "lag_mode_ms": mode,
            "at_mode": float(counts.max() / len(lags)),
            "max_off_ms": int(np.max(np.abs(np.asarray(lags) - mode)))}


def flight_command_timing(signals: Path, gt: Path) -> dict:
    """:func:`command_timing` of a live flight from its files (the companion's ``signals.csv``, the
    simulator's ``--ground-truth`` CSV); unreadable files give ``{"error": ...}``."""
    from companion.app.logs import read_log

    try:
        log = read_log(signals)
        return command_timing(log, _read_gt(gt), sum(1 for k in log if k.startswith("theta_hat")))
    except (OSError, KeyError, ValueError, IndexError) as err:
        return {"error": f"{type(err).__name__}: {err}"}


def _live(args) -> int:
    from companion.app.logs import plot_log, read_log
    from companion.app.session import Companion
    
    from companion.base.net import free_udp_port
    from sim_bridge.process import SimProcess
    

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scn = load("scenario", args.scenario)
    scn = scn.model_copy(update={"plant": scn.plant.model_copy(update={"preset": args.plant})})
    port = free_udp_port()
    base = load("companion")
    seq = base.sequence.model_dump() | {"duration_s": min(args.duration, scn.duration_s)}
    cfg = load("companion", connect=f"udpin:127.0.0.1:{port}", clock="lockstep", output=args.output,
                                sequence=seq)

    def on_term(signum, frame):
        raise SystemExit(128 + signum)

    old = signal.signal(signal.SIGTERM, on_term)
    gt_path = out / "ground_truth.csv"
    print(f"demo: sim-bridge (lockstep, scenario {scn.name}, plant {args.plant}) <-UDP 127.0.0.1:{port}-> companion "
          f"(output {args.output}), mission {seq['duration_s']:.0f} s; logs in {out}", flush=True)
    try:
        with SimProcess(f"udpout:127.0.0.1:{port}", f"{scn.name}.yaml", ground_truth=gt_path,
                        log_path=out / "sim-bridge.log",
                        extra=["--tlog", str(out / "sim.tlog"), "--plant", args.plant]):
            comp = Companion(cfg, scn, out)
            end = comp.run()
    finally:
        signal.signal(signal.SIGTERM, old)
    s = comp.result
    log = read_log(out / "signals.csv")
    try:
        tm = truth_metrics(log, _read_gt(gt_path), s["first_setpoint_boot_ms"], comp.n)
    except Exception as err:  # noqa: BLE001 - the flight summary still prints
        tm = {"error": repr(err)}
    s["truth"] = tm
    (out / "summary.json").write_text(json.dumps(s, indent=2, default=str))
    plots = plot_log(out / "signals.csv")
    print(f"{scn.name}: {s['text']} (exit {end.code}) after {s['flight_s']:.1f} s of flight")
    if "rmse_true_m" in tm:
        print(f"  position RMSE      {tm['rmse_true_m']:.3f} m over the {seq['duration_s']:.0f} s mission (true position)")
        print(f"  fault estimate     mean |theta_hat - theta| {tm['fault_error_mean_abs']:.3f}, "
              f"{tm['fault_error_settled_mean_abs']:.3f} outside the 3 s after each step; "
              f"final max {tm['fault_error_final_max_abs']:.3f}")
        print(f"  final theta        true {np.round(tm['theta_true_final'], 2).tolist()}")
        print(f"                     est. {np.round(tm['theta_hat_final'], 2).tolist()}")
    sm, lat = s["solve_ms"], s["latency_ms"]
    print(f"  solve time         median {sm['median']:.2f} ms, p99 {sm['p99']:.2f} ms; "
          f"telemetry->setpoint median {lat['median']:.2f} ms, p99 {lat['p99']:.2f} ms")
    print(f"  steps              {s['ticks']}, fallbacks {s['fallbacks']}, deadline misses {s['deadline_misses']} "
          "(lockstep: no wall-clock budget)")
    print(f"  plots              {', '.join(str(p) for p in plots)}")
    print(f"  logs               {out}/signals.csv, events.jsonl, link.tlog, summary.json, ground_truth.csv")
    sys.stdout.flush()
    return end.code
