"""Command line: ``companion experiment ...``, ``companion plot DIR``, ``companion demo``."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from companion.config import ConfigError

log = logging.getLogger("companion")


def _floats(s: str) -> list[float]:
    try:
        return [float(v) for v in s.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {s!r}") from None


def _words(s: str) -> list[str]:
    return [v.strip() for v in s.split(",") if v.strip()]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="cmd", required=True)

    exp = sub.add_parser("experiment", help="run an in-process experiment")
    esub = exp.add_subparsers(dest="experiment", required=True)
    f = esub.add_parser("flight", help="fly one scenario in-process")
    f.add_argument("--scenario", required=True, help="scenario YAML (path or name in configs/scenarios)")
    f.add_argument("--out", required=True, help="output directory")
    f.add_argument("--controller", default=None, help="controller preset (default: the scenario's)")
    f.add_argument("--estimator", default="truth", choices=["truth", "ekf", "aekf"])
    f.add_argument("--anomaly", default="none", choices=["none", "esn", "lpf"])
    f.add_argument("--seed", type=int, default=None)
    f.add_argument("--no-plots", action="store_true")

    d = sub.add_parser("demo", help="fly the paper's lemniscate and print a summary")
    d.add_argument("--out", default="out/demo")

    pl = sub.add_parser("plot", help="redraw the figures of a result directory from its saved arrays")
    pl.add_argument("dir")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return _dispatch(args)
    except ConfigError as err:
        print(f"config error:\n{err}", file=sys.stderr)
        return 2


def _dispatch(args) -> int:
    if args.cmd == "plot":
        from companion.experiments.plots import redraw

        for path in redraw(args.dir):
            print(path)
        return 0
    if args.cmd == "demo":
        return _demo(args)
    if args.cmd == "experiment" and args.experiment == "flight":
        return _flight(args)
    raise SystemExit(f"unknown command {args}")


def _flight(args) -> int:
    from companion.config import load_controller, load_scenario
    from companion.experiments.flight import fly, save_flight

    scn = load_scenario(args.scenario)
    ctrl = load_controller(args.controller or scn.controller)
    res = fly(scn, ctrl, estimator=args.estimator, anomaly=args.anomaly, seed=args.seed)
    out = save_flight(res, args.out, plots=not args.no_plots)
    print(json.dumps(res.summary, indent=2))
    print(f"results in {out}")
    return 1 if res.summary["crashed"] else 0


def _demo(args) -> int:
    from companion.config import load_scenario
    from companion.experiments.flight import fly, save_flight

    scn = load_scenario("lemniscate")
    res = fly(scn)
    out = save_flight(res, Path(args.out))
    s = res.summary
    print(f"lemniscate {s['duration_s']:.0f} s, NMPC preset '{s['controller']}', true state fed back")
    print(f"  position RMSE  {s['rmse_xyz_m']:.3f} m   crashed: {s['crashed']}")
    print(f"  solve time     median {s['solve_ms']['median']:.3f} ms, p99 {s['solve_ms']['p99']:.3f} ms")
    print(f"  wall time      {s['wall_s']:.2f} s")
    print(f"  plots          {out}/trajectory3d.png, position_error.png, motors.png")
    return 1 if s["crashed"] else 0
