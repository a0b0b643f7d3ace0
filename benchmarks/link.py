"""Impaired links: the companion process flies the simulator process through the UDP
impairment proxy (``sim_bridge.impair.ImpairProxy``) on loopback; position RMSE against loss rate.

    python benchmarks/link.py --json                            # clean, then loss 0, 2, 5, 10, 20 % with 20 ms jitter
    python benchmarks/link.py --json --loss 0 0.1 --repeats 2   # fewer points, repeated

Topology: ``sim-bridge --link udpout:127.0.0.1:P`` -> proxy listening on P -> the companion's
``udpin:127.0.0.1:C`` (and back to the simulator's bound port). The same impairment in both
directions (loss, one-way delay + uniform jitter), seeded.

Clock: **real time** on both sides. In lockstep the simulator advances one step per setpoint, so
a lost setpoint stalls the plant until the companion re-sends (a "timeout tick" 20 ms later), a
lost ATTITUDE is a step without telemetry, and delay and jitter cost only wall time: the vehicle
would see none of the link's timing, and the figure would measure nothing. In real time the
physics runs at 100 Hz on the wall clock whatever the link does, as a real vehicle does, so lost
or late setpoints are held by the autopilot and lost or late telemetry is predicted by the
estimator: what the RMSE should measure.

RMSE, two of them per flight:
- ``rmse_true_m``, the figure the ratios are of: the plant's true position (the simulator's
  ground-truth CSV) against the reference, over the mission phase, each of the companion's log
  rows matched to the plant at its autopilot time. In real time the simulator's plant and boot
  clocks step together from its start, so plant time = ``time_boot_ms`` / 1000; in lockstep the
  plant steps from the companion's first setpoint (``companion.demo.truth_metrics``). This scores
  what the vehicle did, not the position samples that happened to get through.
- ``rmse_mission_m``, the companion's own figure: the LOCAL_POSITION_NED samples that arrived
  against the reference (paper eq. 14).

``--motors-delay-ms`` sets the companion's ``motors.delay_ms`` (the NMPC plans from the state
predicted to when the motors take the setpoint): the link's one-way delay on the setpoint path.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from companion.app.logs import read_events  # noqa: E402
from companion.base.net import free_udp_port  # noqa: E402
from sim_bridge.process import stop_process  # noqa: E402
from sim_bridge.impair import ImpairProxy, Impairment  # noqa: E402
from companion.demo import flight_command_timing  # noqa: E402

LOSSES = (0.0, 0.02, 0.05, 0.10, 0.20)


def fly_impaired(loss: float = 0.0, jitter_ms: float = 20.0, delay_ms: float = 0.0, scenario: str = "app_lemniscate",
                 duration_s: float | None = None, clock: str = "realtime", seed: int = 1, outage=None,
                 out_dir=None, extra=(), timeout_s: float = 180.0, land_wait_s: float = 0.0,
                 motors_delay_ms: float = 0.0, to_companion: Impairment | None = None) -> dict:
    """One flight through the proxy. ``outage`` = (start after takeoff [s], length [s]) in both
    directions. ``land_wait_s``: after the companion exits, watch the ground truth this long for
    the simulator's own landing (AUTO.LAND, on the ground, disarmed). ``to_companion``: the
    simulator-to-companion direction's own impairment (default: the one both ways)."""
    out = Path(out_dir or tempfile.mkdtemp(prefix="link_"))
    out.mkdir(parents=True, exist_ok=True)
    p_proxy, p_comp = free_udp_port(), free_udp_port()
    gt = out / "gt.csv"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    imp = Impairment(loss=loss, delay_ms=delay_ms, jitter_ms=jitter_ms)
    res = {"loss": loss, "delay_ms": delay_ms, "jitter_ms": jitter_ms, "clock": clock, "scenario": scenario,
           "seed": seed, "outage": outage, "logs": str(out)}
    with ImpairProxy(p_proxy, ("127.0.0.1", p_comp), a2b=to_companion or imp, b2a=imp, seed=seed) as px:
        sim = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--clock", clock, "--seed", str(seed),
                                "--link", f"udpout:127.0.0.1:{p_proxy}", "--bind", "0", "--no-gcs",
                                "--scenario", f"{scenario}.yaml", "--ground-truth", str(gt),
                                "--stats-json", str(out / "sim_stats.json")],
                               cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=open(out / "sim.log", "w"),
                               start_new_session=True)
        args = [sys.executable, "-m", "companion", "run", "--connect", f"udpin:127.0.0.1:{p_comp}",
                "--scenario", scenario, "--clock", clock, "--out", str(out / "companion"), *extra]
        if motors_delay_ms:
            args += ["--config", str(_config_with(out, {"motors": {"delay_ms": motors_delay_ms}}))]
        if duration_s is not None:
            args += ["--duration", f"{duration_s:g}"]
        comp = subprocess.Popen(args, cwd=REPO, env=env, stdout=open(out / "companion.stdout", "w"),
                                stderr=open(out / "companion.log", "w"), start_new_session=True)
        try:
            if outage is not None:
                t_end = time.monotonic() + 90
                while time.monotonic() < t_end and comp.poll() is None:
                    if any(e.get("event") == "takeoff" for e in read_events(out / "companion")):
                        break
                    time.sleep(0.05)
                time.sleep(outage[0])
                px.outage(outage[1])
                res["outage_started_wall"] = time.time()
            try:
                comp.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                res["timed_out"] = True
            if land_wait_s > 0:
                t_end = time.monotonic() + land_wait_s
                while time.monotonic() < t_end and not _landed(gt):
                    time.sleep(0.25)
            res["proxy"] = px.stats()
        finally:
            for p in (comp, sim):
                stop_process(p, grace=15.0)
    s = json.loads((out / "companion" / "summary.json").read_text()) if (out / "companion" / "summary.json").exists() else {}
    res.update({"exit_code": comp.returncode, "end": s.get("end"), "rmse_mission_m": s.get("rmse_mission_m"),
                "estimate_age_ms": s.get("estimate_age_ms"), "fusion_lag_ms": s.get("fusion_lag_ms"), "late_rows": s.get("late_rows"),
                "ticks": s.get("ticks"), "timeout_ticks": s.get("timeout_ticks"),
                "deadline_miss_rate": s.get("deadline_miss_rate"), "fallbacks": s.get("fallbacks"),
                "stale_rows": s.get("measurement", {}).get("stale_attitude_rows"),
                "link_delay": s.get("link_delay"),
                "events": [e.get("event") for e in read_events(out / "companion")]})
    res["sim_modes"] = _modes(gt)
    res["sim_landed_disarmed"] = _landed(gt)
    res["rmse_true_m"] = _rmse_true(out / "companion", gt, clock, s)
    res["command_timing"] = flight_command_timing(out / "companion" / "signals.csv", gt)
    return res


def _config_with(out: Path, update: dict) -> Path:
    """The shipped companion settings with ``update`` on top, written for this flight."""
    import yaml

    from companion.base.config import read_yaml, resolve

    base = read_yaml(resolve("companion.yaml"))
    for k, v in update.items():
        base[k] = {**base.get(k, {}), **v} if isinstance(v, dict) else v
    path = out / "companion.yaml"
    path.write_text(yaml.safe_dump(base))
    return path


def _rmse_true(comp_dir: Path, gt: Path, clock: str, summary: dict) -> float | None:
    """The plant's true position against the reference over the mission (module docstring)."""
    from companion.app.logs import PHASE_CODES, read_log
    from companion.demo import _read_gt, truth_metrics

    try:
        log = read_log(comp_dir / "signals.csv")
        if not np.any(log["phase"] == PHASE_CODES["mission"]):
            return None  # no mission flown (a failsafe before it): nothing to score
        t0 = 0.0 if clock == "realtime" else float(summary["first_setpoint_boot_ms"])
        n = sum(1 for k in log if k.startswith("theta_hat"))
        return float(truth_metrics(log, _read_gt(gt), t0, n)["rmse_true_m"])
    except (OSError, KeyError, ValueError, TypeError, IndexError):
        return None


def _modes(gt) -> list[str]:
    """The simulator's mode sequence (changes only) from its ground truth."""
    out = []
    try:
        with open(gt) as f:
            for r in csv.DictReader(f):
                if not out or out[-1] != r["mode"]:
                    out.append(r["mode"])
    except OSError:
        pass
    return out


def _landed(gt) -> bool:
    """The simulator's own failsafe landed the vehicle: AUTO.LAND (or the RC-less Position /
    Altitude / Manual descent of COM_OBL_RC_ACT 0-2, PX4's default 0) seen, now disarmed on the ground."""
    try:
        with open(gt, "rb") as f:
            f.seek(0, 2)
            f.seek(max(0, f.tell() - 4000))
            tail = f.read().decode(errors="replace").splitlines()[-2:]
        with open(gt) as f:
            head = f.readline().strip().split(",")
        seen_land = bool({"AUTO.LAND", "POSCTL", "ALTCTL", "MANUAL"} & set(_modes(gt)))
        r = dict(zip(head, tail[-1].split(",")))
        return seen_land and r.get("armed") == "0" and float(r.get("z", "1")) < 0.05
    except (OSError, ValueError, IndexError):
        return False


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--loss", type=float, nargs="+", default=list(LOSSES), help="loss rates (both directions)")
    p.add_argument("--jitter-ms", type=float, default=20.0)
    p.add_argument("--delay-ms", type=float, default=0.0)
    p.add_argument("--motors-delay-ms", type=float, default=0.0, help="the companion's motors.delay_ms on the impaired points")
    p.add_argument("--scenario", default="app_lemniscate")
    p.add_argument("--clock", choices=["realtime", "lockstep"], default="realtime")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if not 1 <= a.repeats <= 10 or len(a.loss) > 20:
        p.error("--repeats in 1..10, at most 20 loss rates")
    if not 0.0 <= a.motors_delay_ms <= 200.0:
        p.error(f"--motors-delay-ms {a.motors_delay_ms:g}: expected 0..200 ms (the companion's motors.delay_ms)")
    rows = []
    t0 = time.monotonic()
    plan = [(0.0, 0.0)] * a.repeats + [(loss, a.jitter_ms) for loss in a.loss for _ in range(a.repeats)]
    seen = {}
    for loss, jit in plan:
        k = seen[(loss, jit)] = seen.get((loss, jit), -1) + 1
        impaired = bool(loss or jit)
        r = fly_impaired(loss, jit, a.delay_ms if impaired else 0.0, a.scenario, clock=a.clock, seed=1 + k,
                         motors_delay_ms=a.motors_delay_ms if impaired else 0.0)
        print(f"[link] loss {loss:.0%} jitter {jit:g} ms: {r['end']} rmse true {r['rmse_true_m']} m, "
              f"received {r['rmse_mission_m']} m, stale rows {r['stale_rows']}", file=sys.stderr, flush=True)
        r["motors_delay_ms"] = a.motors_delay_ms if impaired else 0.0
        rows.append({k2: r[k2] for k2 in ("loss", "jitter_ms", "delay_ms", "motors_delay_ms", "seed", "end",
                                          "rmse_true_m", "rmse_mission_m", "link_delay", "ticks",
                                          "timeout_ticks", "deadline_miss_rate", "fallbacks", "stale_rows",
                                          "estimate_age_ms", "fusion_lag_ms", "late_rows")})
    def clean_mean(key):
        v = [r[key] for r in rows if r["loss"] == 0 and r["jitter_ms"] == 0 and r[key] is not None]
        return float(np.mean(v)) if v else math.nan

    base, base_rx = clean_mean("rmse_true_m"), clean_mean("rmse_mission_m")
    for r in rows:
        r["ratio_to_clean"] = round(r["rmse_true_m"] / base, 2) if base and r["rmse_true_m"] else None
        r["ratio_to_clean_received"] = round(r["rmse_mission_m"] / base_rx, 2) if base_rx and r["rmse_mission_m"] else None
    res = {"scenario": a.scenario, "clock": a.clock, "jitter_ms": a.jitter_ms, "delay_ms": a.delay_ms,
           "motors_delay_ms": a.motors_delay_ms,
           "rmse_source": "rmse_true_m: the plant's ground truth vs the reference over the mission (ratio_to_clean); "
                          "rmse_mission_m: the received position samples (ratio_to_clean_received)",
           "clean_rmse_true_m": base, "clean_rmse_received_m": base_rx, "points": rows,
           "wall_s": round(time.monotonic() - t0, 1)}
    print(json.dumps(res, indent=2, default=str))
    return 0 if all(r["end"] == "COMPLETED" for r in rows if r["loss"] <= 0.1) else 1
    # (the clean point -- no loss, no jitter -- is flown first: the reference of ratio_to_clean)


if __name__ == "__main__":
    sys.exit(main())
