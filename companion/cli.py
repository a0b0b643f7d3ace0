"""Command line: ``companion experiment ...``, ``companion plot DIR``, ``companion demo``.

The experiments' arguments are parsed here and handed to the experiment functions
(:mod:`companion.experiments`), which know nothing of the command line.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from companion.base.config import ConfigError, load
from companion.base.threads import one_blas_thread

log = logging.getLogger("companion")


def _floats(s: str) -> list[float]:
    try:
        return [float(v) for v in s.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {s!r}") from None


def _ints(s: str) -> list[int]:
    try:
        return [int(v) for v in s.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from None


def _words(s: str) -> list[str]:
    return [v.strip() for v in s.split(",") if v.strip()]


FLIGHT_COMMANDS = ("run", "warmup")  # what a companion board runs: their parser imports no experiment code


def build_parser(flight_only: bool = False) -> argparse.ArgumentParser:
    """The command line; ``flight_only``: without the anomaly experiments' subcommands (their
    defaults come from :mod:`companion.experiments.anomaly_exp`, which ``companion run`` does not need)."""
    p = argparse.ArgumentParser(prog="companion", description=__doc__.split("\n\n")[0])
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
    _plant_arg(f)
    f.set_defaults(func=_flight)

    fs = esub.add_parser("fault-sweep", help="paper III-A / Fig. 3: symmetric fault sweep, EKF vs AEKF")
    fs.add_argument("--out", required=True)
    fs.add_argument("--levels", type=_floats, default=None, help="comma-separated fault levels (default 0.00..0.70 step 0.01)")
    fs.add_argument("--trials", type=int, default=5)
    fs.add_argument("--estimators", type=_words, default=["ekf", "aekf"])
    fs.add_argument("--controller", default=None)
    fs.add_argument("--scenario", default="fault_sweep")
    fs.add_argument("--duration", type=float, default=None, help="shorten the flights [s]")
    _plant_arg(fs)
    _campaign_args(fs)
    fs.set_defaults(func=_fault_sweep)

    asy = esub.add_parser("asymmetric", help="paper III-B / Fig. 4: the eq. (15) asymmetric faults")
    asy.add_argument("--out", required=True)
    asy.add_argument("--trials", type=int, default=5)
    asy.add_argument("--controller", default=None)
    asy.add_argument("--scenario", default="asymmetric")
    asy.add_argument("--duration", type=float, default=None, help="shorten the flight [s]")
    _plant_arg(asy)
    _campaign_args(asy)
    asy.set_defaults(func=_asymmetric)

    ms = esub.add_parser("motor-sweep", help="one motor (or opposite pair) at a time: max_tolerated per motor, "
                                             "for each controller and estimator")
    ms.add_argument("--out", required=True)
    ms.add_argument("--motors", type=_ints, default=[1, 2, 3, 4, 5, 6], help="comma-separated motors 1..6 (PX4 order)")
    ms.add_argument("--pairs", action="store_true", help="also the opposite pairs 1+2, 3+4, 5+6 at equal theta")
    ms.add_argument("--levels", type=_floats, default=None, help="comma-separated levels in [0, 1] (default 0.0..0.9 step 0.1)")
    ms.add_argument("--trials", type=int, default=3, help="noise seeds per level (1000, 1001, ...)")
    ms.add_argument("--reference", default="hover", choices=["hover", "lemniscate"])
    ms.add_argument("--controllers", type=_words, default=["nmpc", "px4-cascade"], help="nmpc, px4-cascade")
    ms.add_argument("--estimators", type=_words, default=["aekf"], help="truth, ekf, aekf")
    ms.add_argument("--anomaly", default="esn", choices=["none", "esn", "lpf"], help="detector in front of the estimators")
    ms.add_argument("--controller", default=None, help="NMPC preset (default: the scenario's)")
    ms.add_argument("--cascade-config", default="cascade.yaml", help="gains of the px4-cascade controller")
    ms.add_argument("--duration", type=float, default=None, help="shorten the flights [s]")
    _plant_arg(ms)
    _campaign_args(ms)
    ms.set_defaults(func=_motor_sweep)

    rl = esub.add_parser("rotor-loss", help="a whole rotor (or an opposite pair) stops at 5 s: detection, "
                                            "isolation, flight on the rest, landing")
    rl.add_argument("--out", required=True)
    rl.add_argument("--rotors", type=_ints, default=[1, 2, 3, 4, 5, 6], help="comma-separated rotors 1..6 (PX4 order)")
    rl.add_argument("--pairs", action="store_true", help="also the opposite pairs 1+2, 3+4, 5+6 stopped together")
    rl.add_argument("--reference", default="hover", choices=["hover", "lemniscate"])
    _plant_arg(rl)
    rl.add_argument("--trials", type=int, default=3, help="noise seeds per rotor (2000, 2001, ...)")
    rl.add_argument("--healthy", type=float, default=0.0, metavar="S",
                    help="also fly S seconds of healthy flights and count false declarations")
    rl.add_argument("--estimator", default="aekf", choices=["aekf"], help="the estimator that names the rotor")
    rl.add_argument("--anomaly", default="esn", choices=["none", "esn", "lpf"], help="detector in front of it")
    rl.add_argument("--land-after", type=float, default=5.0, help="land this long after the detection [s]")
    _campaign_args(rl)
    rl.set_defaults(func=_rotor_loss)

    if not flight_only:
        _anomaly_experiments(esub)

    pl = sub.add_parser("plot", help="redraw the figures of a result directory (or a flight log) from saved data")
    pl.add_argument("dir")
    pl.set_defaults(func=_plot)

    # Subcommands that live with their own code: each module has register(subparsers).
    import importlib

    for mod, target in (("companion.demo", sub), ("companion.app.cli", sub)):
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as err:
            if not (err.name and mod.startswith(err.name)):  # the module itself is absent
                raise
            continue
        m.register(target)
    return p


def _plant_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plant", default=None, metavar="NAME",
                   help="what flies: paper (the controller's own equations, the paper's figures), matched or "
                        "realistic (the rotor-level plant's presets, configs/plants/) or a preset file "
                        "(default: the scenario's plant.preset, paper unless it says otherwise)")


def _campaign_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: all cores)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address tcp://HOST:PORT (default: local)")
    p.add_argument("--no-progress", action="store_true")


# ------------------------------------------------------------------ the anomaly experiments (Fig. 5, Fig. 6)
def _signal_args(p: argparse.ArgumentParser) -> None:
    from companion.experiments.anomaly_exp import SIGNAL_FLIGHT

    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="noise / reservoir seed")
    p.add_argument("--flight-seed", type=int, default=SIGNAL_FLIGHT["seed"],
                   help="seed of the lemniscate flight the signals come from")
    p.add_argument("--duration", type=float, default=SIGNAL_FLIGHT["duration_s"],
                   help="length of that flight [s] (first half trains, second half tests)")
    p.add_argument("--scheduler", default=None, help="fly it on a Dask scheduler tcp://HOST:PORT (default: local)")
    p.add_argument("--no-progress", action="store_true")


def _anomaly_experiments(esub) -> None:
    """``companion experiment esn-noise | anomaly-mcc | esn-real | sensor-faults | train-detector``.
    Every one saves its arrays and ``summary.json`` (with ``kind``) first and then draws its
    figures, so ``companion plot DIR`` redraws them without recomputing."""
    p = esub.add_parser("esn-noise", help="paper III-C / Fig. 5: ESN vs moving average under white noise")
    _signal_args(p)
    p.add_argument("--levels", type=_floats, default=None, help="noise levels as fractions (default 0..1 step 0.01)")
    p.add_argument("--repeats", type=int, default=5)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--adapt", dest="adapt", action="store_const", const=True, default=None,
                      help="keep RLS-training the ESN during the test (the detector's configured default)")
    mode.add_argument("--frozen", dest="adapt", action="store_const", const=False,
                      help="freeze the trained readout during the test")
    p.set_defaults(func=_esn_noise)

    p = esub.add_parser("anomaly-mcc", help="paper III-D / Fig. 6: spike-detection MCC heatmaps")
    _signal_args(p)
    p.add_argument("--periods", type=_ints, default=None, help="spike periods [samples] (default 10..100 step 10)")
    p.add_argument("--betas", type=_floats, default=None, help="spike amplitudes [sigma] (default 1..10)")
    p.add_argument("--noise-level", type=float, default=0.0, help="extra white noise, fraction of the signal range")
    p.set_defaults(func=_anomaly_mcc)

    p = esub.add_parser("esn-real", help="the ESN detector (and with --estimator the AEKF) on a real PX4 log (ULog)")
    p.add_argument("--ulog", required=True, help="PX4 flight log (.ulg)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--levels", type=_floats, default=None, help="added noise levels as fractions (default 0..0.5 step 0.01)")
    p.add_argument("--trials", type=int, default=5, help="noise repeats per level")
    p.add_argument("--periods", type=_ints, default=None, help="spike periods [samples] (default 10..100 step 10)")
    p.add_argument("--betas", type=_floats, default=None, help="spike amplitudes [sigma] (default 1..10)")
    p.add_argument("--seed", type=int, default=0, help="noise / reservoir seed")
    p.add_argument("--estimator", action="store_true",
                   help="also run the AEKF open loop on the log's attitude, position and motor outputs")
    p.add_argument("--vehicle", default=None, help="vehicle YAML for --estimator (default configs/vehicles/auav_x21_quad.yaml)")
    p.set_defaults(func=_esn_real)

    p = esub.add_parser("sensor-faults", help="eq. (15) faults + measurement spikes: AEKF with vs without ESN gating")
    p.add_argument("--out", required=True)
    p.add_argument("--trials", type=int, default=5, help="noise seeds per method")
    p.add_argument("--methods", type=_words, default=["esn", "none"], help="comma-separated: esn, lpf, none")
    p.add_argument("--scenario", default="sensor_faults")
    p.add_argument("--duration", type=float, default=None, help="shorten the flights [s]")
    _campaign_args(p)
    p.set_defaults(func=_sensor_faults)

    p = esub.add_parser("train-detector", help="train the anomaly detector on simulated flights and save it")
    p.add_argument("--out", default=None, help="output .npz (default: configs/detectors/<kind>_default.npz)")
    p.add_argument("--kind", default="esn", choices=["esn", "lpf"])
    p.add_argument("--duration-scale", type=float, default=1.0, help="shorten the training flights (tests)")
    _campaign_args(p)
    p.set_defaults(func=_train_detector)


def _signal_flight(args) -> dict:
    return {"seed": args.flight_seed, "duration_s": args.duration, "scheduler": args.scheduler,
            "progress": not args.no_progress}


def _brief(res: dict, keys) -> str:
    return json.dumps({k: res[k] for k in keys if k in res}, indent=2)


def _esn_noise(args) -> int:
    from companion.experiments import anomaly_exp as ex

    res = ex.run_esn_noise(args.out, flight=_signal_flight(args),
                           noise_levels=args.levels, repeats=args.repeats, seed=args.seed, adapt=args.adapt)
    print(_brief(res, ("kind", "esn_below_lpf_fraction", "target_roll_and_y_below_everywhere")))
    print(f"results in {args.out}")
    return 0


def _anomaly_mcc(args) -> int:
    from companion.experiments import anomaly_exp as ex

    res = ex.run_anomaly_mcc(args.out, flight=_signal_flight(args),
                             periods=args.periods, betas=args.betas, seed=args.seed,
                             noise_level=args.noise_level)
    print(_brief(res, ("kind", "esn_ge_lpf_fraction", "esn_ge_lpf_fraction_per_signal", "mean_mcc",
                       "target_esn_ge_lpf_in_70pct")))
    print(f"results in {args.out}")
    return 0


def _esn_real(args) -> int:
    from companion.experiments import esn_real
    from companion.sources.ulog import ULogError

    try:
        res = esn_real.run(args.ulog, args.out, levels=args.levels, trials=args.trials, periods=args.periods,
                           betas=args.betas, seed=args.seed, estimator=args.estimator, vehicle=args.vehicle)
    except ULogError as err:
        print(f"companion experiment esn-real: {err}", file=sys.stderr)
        return 2
    print(json.dumps({"kind": res["kind"], "targets": res["targets"],
                      **({"estimator": res["estimator"].get("finding")} if "estimator" in res else {})}, indent=2))
    print(f"results in {args.out}")
    return 0


def _sensor_faults(args) -> int:
    from companion.experiments import sensor_faults as sf

    res = sf.run(args.out, trials=args.trials, methods=tuple(args.methods), scenario=args.scenario,
                 duration_s=args.duration, workers=args.workers, scheduler=args.scheduler,
                 progress=not args.no_progress)
    print(_brief(res, ["kind", *res["methods"], "fault_error_ratio_none_over", "target_esn_halves_fault_error"]))
    print(f"results in {args.out}")
    return 0


def _train_detector(args) -> int:
    from companion.experiments import anomaly_exp as ex

    res = ex.train_detector(args.out, kind=args.kind, workers=args.workers, scheduler=args.scheduler,
                            progress=not args.no_progress, duration_scale=args.duration_scale)
    print(json.dumps(res, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    words = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")]
    args = build_parser(flight_only=bool(words) and words[0] in FLIGHT_COMMANDS).parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    blas = one_blas_thread()
    logging.getLogger(__name__).debug("BLAS threads: %s", blas)
    try:
        return _dispatch(args)
    except ConfigError as err:
        print(f"config error:\n{err}", file=sys.stderr)
        return 2


def _dispatch(args) -> int:
    return args.func(args)  # every subcommand's parser names its handler


# ------------------------------------------------------------------ handlers of the experiments
def _motor_sweep(args) -> int:
    from companion.experiments import motor_sweep

    try:
        s = motor_sweep.motor_sweep(
            args.out, motors=args.motors, pairs=args.pairs, levels=args.levels, trials=args.trials,
            reference=args.reference, controllers=args.controllers, estimators=args.estimators,
            anomaly=args.anomaly, controller=args.controller, cascade_config=args.cascade_config,
            workers=args.workers, scheduler=args.scheduler, progress=not args.no_progress,
            duration_s=args.duration, plant=args.plant)
    except ValueError as err:
        if isinstance(err, ConfigError):
            raise
        print(f"companion experiment motor-sweep: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({"max_tolerated": {c: {e: {g: r["max_tolerated"] for g, r in v.items()}
                                            for e, v in est.items()} for c, est in s["results"].items()}},
                     indent=2))
    print(f"results in {args.out}")
    return 0


def _rotor_loss(args) -> int:
    from companion.experiments import rotor_loss

    try:
        s = rotor_loss.rotor_loss(args.out, rotors=args.rotors, pairs=args.pairs, reference=args.reference,
                                  plant=args.plant or "paper", trials=args.trials, healthy_s=args.healthy,
                                  estimator=args.estimator, anomaly=args.anomaly, land_after_s=args.land_after,
                                  workers=args.workers, scheduler=args.scheduler, progress=not args.no_progress)
    except ValueError as err:
        if isinstance(err, ConfigError):
            raise
        print(f"companion experiment rotor-loss: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(s["aggregate"], indent=2))
    print(f"results in {args.out}")
    return 0


def _fig3_fig4_args(args) -> dict:
    return dict(workers=args.workers, scheduler=args.scheduler, progress=not args.no_progress,
                controller=args.controller, scenario=args.scenario, trials=args.trials,
                duration_s=args.duration, plant=args.plant)


def _fault_sweep(args) -> int:
    from companion.experiments import campaigns

    s = campaigns.fault_sweep(args.out, levels=args.levels, estimators=tuple(args.estimators), **_fig3_fig4_args(args))
    print(json.dumps(s, indent=2))
    print(f"results in {args.out}")
    return 0


def _asymmetric(args) -> int:
    from companion.experiments import campaigns

    s = campaigns.asymmetric(args.out, **_fig3_fig4_args(args))
    print(json.dumps(s, indent=2))
    print(f"results in {args.out}")
    return 0


def _plot(args) -> int:
    """``companion plot DIR``: an experiment's result directory (its registered figures), or a live
    flight's log (``companion run``'s signals.csv)."""
    p = Path(args.dir)
    if p.is_file():
        from companion.app.logs import plot_log

        paths = plot_log(p)
    else:
        from companion.experiments.figures import redraw

        try:
            paths = redraw(p)
        except ValueError as err:
            print(f"companion plot: {err}", file=sys.stderr)
            return 2
    for out in paths:
        print(out)
    return 0


def _flight(args) -> int:
    from companion.experiments.flight import fly, save_flight

    scn = load("scenario", args.scenario)
    ctrl = load("controller", args.controller or scn.controller)
    cascade = load("cascade", args.cascade_config) if args.controller_kind == "px4-cascade" else None
    res = fly(scn, ctrl, estimator=args.estimator, anomaly=args.anomaly, seed=args.seed,
              controller_kind=args.controller_kind, cascade=cascade, plant=args.plant)
    out = save_flight(res, args.out, plots=not args.no_plots)
    print(json.dumps(res.summary, indent=2))
    print(f"results in {out}")
    return 1 if res.summary["crashed"] else 0


