"""The latency of `--output motors` on real PX4 v1.13.3 (no lockstep) flying our plant, measured
from the logs of one flight, and that flight's figures.

    python benchmarks/px4_latency.py --duration 12 --json out.json     # lemniscate, realistic plant, instance 60
    python benchmarks/px4_latency.py --duration 12 --plant matched
    python benchmarks/px4_latency.py --duration 12 --sim-scenario px4_hil_lemniscate --set estimator=aekf
    python benchmarks/px4_latency.py --set motors.delay_ms=35 --param EKF2_GPS_DELAY=110

One flight on ``tests/harness/px4hil.V113Bench`` (sim-bridge --px4-sim --px4-realtime and PX4
v1.13.3 bin-nolockstep with the pass-through mixer of docs/px4.md; needs ../shared/px4/v1.13.3
relative to the repository root) with ``configs/companion_px4_hil_v113.yaml`` (``--set KEY=VALUE``
changes a key of a copy, dotted for nested keys; values are YAML). Printed (and with ``--json``
written):

- command path: wall time from each distinct SET_ACTUATOR_CONTROL_TARGET in the companion's tlog to
  the simulator's receipt of the HIL_ACTUATOR_CONTROLS carrying the same six controls (its
  ``--px4-timing-log``): median, 95th percentile, in ms and in plant steps (4 ms);
  The receipt time is when the simulator parses the message: it reads while it waits for its next
  step, so a message that comes during a step's computation is stamped that much late.
- telemetry path: the lag that best aligns PX4's ATTITUDE (roll, pitch, their rates) and
  LOCAL_POSITION_NED (north, east and their velocities) with the plant's ground truth on the wall
  clock, once at the companion's receipt and once at PX4's own stamp (EKF2's delay and the plant's
  sensor delay included), and the companion's own step (ATTITUDE received -> setpoint sent);
- the flight: end, the plant's truth against the reference in PX4's local frame (RMSE by phase),
  the largest tilt, the load average before and after.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from companion.app.logs import read_events  # noqa: E402
from tests.harness import px4hil  # noqa: E402

CONFIG = REPO / "configs" / "companion_px4_hil_v113.yaml"


def config_with(sets: list[str], into: Path, base: Path = CONFIG) -> Path:
    """``base`` (the v1.13 config) with ``KEY=VALUE`` changes (dotted keys, YAML values), written to ``into``."""
    data = yaml.safe_load(base.read_text())
    for s in sets:
        key, sep, val = s.partition("=")
        if not sep:
            raise SystemExit(f"--set {s!r}: expected KEY=VALUE")
        d = data
        *path, last = key.strip().split(".")
        for k in path:
            d = d.setdefault(k, {})
        d[last] = yaml.safe_load(val)
    into.write_text(yaml.safe_dump(data, sort_keys=False))
    return into


def stats_ms(x: np.ndarray) -> dict:
    if not len(x):
        return {"n": 0}
    return {"n": int(len(x)), "median_ms": round(float(np.median(x)) * 1000, 2),
            "p95_ms": round(float(np.percentile(x, 95)) * 1000, 2), "min_ms": round(float(np.min(x)) * 1000, 2),
            "median_steps": round(float(np.median(x)) / px4hil.STEP_S, 2)}


def companion_step(tl: dict) -> np.ndarray:
    """Seconds from each ATTITUDE received to the next setpoint sent (the companion's own step)."""
    ws, wa = tl["sent"][:, 0], tl["att"][:, 0]
    j = np.searchsorted(ws, wa)
    ok = j < len(ws)
    d = ws[j[ok]] - wa[ok]
    return d[d < 0.05]


def run(args) -> dict:
    if args.keep:
        Path(args.keep).mkdir(parents=True, exist_ok=True)  # the flight's files go in a new folder in it
    tmp = Path(tempfile.mkdtemp(prefix="px4-latency-", dir=args.keep))
    cfg = config_with(args.set, tmp / "companion.yaml")
    scenario = args.scenario
    if args.scenario_set:
        src = REPO / "configs" / "scenarios" / f"{args.scenario}.yaml"
        scenario = str(config_with(args.scenario_set, tmp / f"{args.scenario}.yaml", src))
    params = {}
    for s in args.param:
        k, _, v = s.partition("=")
        params[k.strip()] = v.strip()
    bench = px4hil.V113Bench(tmp, args.instance, plant=args.plant, scenario=args.sim_scenario or args.scenario, wind=args.wind,
                             params=params)
    load_before = os.getloadavg()
    out = tmp / "flight"
    result = {"plant": args.plant, "scenario": args.scenario, "sim_scenario": bench.scenario, "set": args.set,
              "scenario_set": args.scenario_set, "px4_params": bench.params, "dir": str(tmp),
              "uptime_before": [round(v, 2) for v in load_before]}
    t0 = time.monotonic()
    try:
        bench.start()
        extra = ["--duration", str(args.duration)] if args.duration else []
        p = subprocess.run(["nice", "-n", "5", *bench.companion_args(cfg, scenario, out, *extra)], cwd=REPO,
                           capture_output=True, text=True, timeout=args.timeout)
        result["exit"] = p.returncode
        result["companion_tail"] = (p.stdout + p.stderr)[-600:]
    except subprocess.TimeoutExpired:
        result["exit"] = None
    finally:
        result["wall_s"] = round(time.monotonic() - t0, 1)
        result["uptime_after"] = [round(v, 2) for v in os.getloadavg()]
        time.sleep(1.0)
        bench.stop()
    s = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    result["end"] = s.get("end")
    result["events"] = [f"{e.get('event')}: {e.get('text')}" for e in read_events(out)][-8:]
    if not (out / "link.tlog").exists():
        result["error"] = "the companion left no link.tlog: it never connected (see companion_tail)"
        return result
    tl = px4hil.read_tlog(out / "link.tlog", bench.px4.sysid)
    steps, rx = px4hil.read_timing(bench.timing_path)
    result["hil_actuator_controls_hz"] = round(len(rx["wall_s"]) / max(1e-9, rx["wall_s"][-1] - rx["wall_s"][0]), 1)
    result["setpoints_hz"] = round(len(tl["sent"]) / max(1e-9, tl["sent"][-1, 0] - tl["sent"][0, 0]), 1)
    result["command_path"] = stats_ms(px4hil.command_latency(tl["sent"], rx))
    window = px4hil.flight_window(bench.truth(), steps)
    if window is not None:
        result["telemetry_path"] = px4hil.telemetry_latency(tl, bench.truth(), steps, *window)
    result["companion_step"] = stats_ms(companion_step(tl))
    try:
        result["flight"] = px4hil.flight_figures(bench, out, tl, steps)
    except (AssertionError, ValueError, KeyError) as err:
        result["flight"] = {"error": str(err)}
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--instance", type=int, default=60, help="PX4_INSTANCE (default 60)")
    ap.add_argument("--plant", default="realistic", help="realistic | matched")
    ap.add_argument("--wind", default="calm", help="sim-bridge --wind (default calm)")
    ap.add_argument("--scenario", default="px4_hil_motors_lemniscate", help="what the companion flies")
    ap.add_argument("--sim-scenario", default=None,
                    help="the simulator's scenario, for its fault schedule (default --scenario; "
                         "px4_hil_lemniscate: the 30 %% loss on motor 1, 12 s after arming)")
    ap.add_argument("--duration", type=float, default=None, help="companion --duration [s]")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="change the companion config")
    ap.add_argument("--scenario-set", action="append", default=[], metavar="KEY=VALUE",
                    help="change the scenario the companion flies (e.g. plant.preset=realistic)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="a PX4 parameter to set")
    ap.add_argument("--timeout", type=float, default=300.0)
    ap.add_argument("--keep", default=None, help="directory for the flight's files (default a temporary one)")
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args(argv)
    res = run(args)
    text = json.dumps(res, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
