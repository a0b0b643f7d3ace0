"""Command line: ``companion experiment ...``, ``companion plot DIR``, ``companion demo``."""
from __future__ import annotations

import argparse
import json
import logging
import sys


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
    f.add_argument("--controller", default=None, help="NMPC preset (default: the scenario's)")
    f.add_argument("--controller-kind", default="nmpc", choices=["nmpc", "px4-cascade"],
                   help="nmpc (the preset above) or px4-cascade (the PX4-style baseline, gains in --cascade-config)")
    f.add_argument("--cascade-config", default="cascade.yaml",
                   help="gains of the px4-cascade controller (path or name in configs/)")
    f.add_argument("--estimator", default="truth", choices=["truth", "ekf", "aekf"])
    f.add_argument("--anomaly", default="none", choices=["none", "esn", "lpf"])
    f.add_argument("--seed", type=int, default=None)
    f.add_argument("--no-plots", action="store_true")

    fs = esub.add_parser("fault-sweep", help="paper III-A / Fig. 3: symmetric fault sweep, EKF vs AEKF")
    fs.add_argument("--out", required=True)
    fs.add_argument("--levels", type=_floats, default=None, help="comma-separated fault levels (default 0.00..0.70 step 0.01)")
    fs.add_argument("--trials", type=int, default=5)
    fs.add_argument("--estimators", type=_words, default=["ekf", "aekf"])
    fs.add_argument("--controller", default=None)
    fs.add_argument("--scenario", default="fault_sweep")
    _campaign_args(fs)

    asy = esub.add_parser("asymmetric", help="paper III-B / Fig. 4: the eq. (15) asymmetric faults")
    asy.add_argument("--out", required=True)
    asy.add_argument("--trials", type=int, default=5)
    asy.add_argument("--controller", default=None)
    asy.add_argument("--scenario", default="asymmetric")
    asy.add_argument("--duration", type=float, default=None, help="shorten the flight [s]")
    _campaign_args(asy)

    pl = sub.add_parser("plot", help="redraw the figures of a result directory (or a flight log) from saved data")
    pl.add_argument("dir")

    # Subcommands that live with their own code: each module has register(subparsers).
    import importlib

    for mod, target in (("companion.demo", sub), ("companion.app.cli", sub),
                        ("companion.experiments.anomaly_cli", esub)):
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as err:
            if not (err.name and mod.startswith(err.name)):  # the module itself is absent
                raise
            continue
        m.register(target)
    return p


def _campaign_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: all cores)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address tcp://HOST:PORT (default: local)")
    p.add_argument("--no-progress", action="store_true")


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
    if getattr(args, "func", None) is not None:
        return args.func(args)
    if args.cmd == "plot":
        from companion.experiments.plots import redraw

        for path in redraw(args.dir):
            print(path)
        return 0
    if args.cmd == "experiment" and args.experiment == "flight":
        return _flight(args)
    if args.cmd == "experiment" and args.experiment in ("fault-sweep", "asymmetric"):
        from companion.experiments import campaigns

        common = dict(workers=args.workers, scheduler=args.scheduler, progress=not args.no_progress,
                      controller=args.controller, scenario=args.scenario, trials=args.trials)
        if args.experiment == "fault-sweep":
            s = campaigns.fault_sweep(args.out, levels=args.levels, estimators=tuple(args.estimators), **common)
        else:
            s = campaigns.asymmetric(args.out, duration_s=args.duration, **common)
        print(json.dumps(s, indent=2))
        print(f"results in {args.out}")
        return 0
    raise SystemExit(f"unknown command {args}")


def _flight(args) -> int:
    from companion.config import load_controller, load_scenario
    from companion.experiments.flight import fly, save_flight

    from companion.core.cascade import load_cascade

    scn = load_scenario(args.scenario)
    ctrl = load_controller(args.controller or scn.controller)
    cascade = load_cascade(args.cascade_config) if args.controller_kind == "px4-cascade" else None
    res = fly(scn, ctrl, estimator=args.estimator, anomaly=args.anomaly, seed=args.seed,
              controller_kind=args.controller_kind, cascade=cascade)
    out = save_flight(res, args.out, plots=not args.no_plots)
    print(json.dumps(res.summary, indent=2))
    print(f"results in {out}")
    return 1 if res.summary["crashed"] else 0


