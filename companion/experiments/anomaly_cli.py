"""``companion experiment esn-noise | anomaly-mcc | esn-real | sensor-faults | train-detector``.

Registered by :func:`companion.cli.build_parser` through :func:`register`. Every experiment
saves its arrays and ``summary.json`` (with ``kind``) first and then draws its figures, so
``companion plot DIR`` redraws them without recomputing.
"""
from __future__ import annotations

import argparse
import json
import sys

from companion.cli import _campaign_args, _floats, _words


def _ints(s: str) -> list[int]:
    try:
        return [int(v) for v in s.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from None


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


def register(esub) -> None:
    p = esub.add_parser("esn-noise", help="paper III-C / Fig. 5: ESN vs moving average under white noise")
    _signal_args(p)
    p.add_argument("--levels", type=_floats, default=None, help="noise levels as fractions (default 0..1 step 0.01)")
    p.add_argument("--repeats", type=int, default=5)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--adapt", dest="adapt", action="store_const", const=True, default=None,
                      help="keep RLS-training the ESN during the test (the detector's configured default)")
    mode.add_argument("--frozen", dest="adapt", action="store_const", const=False,
                      help="freeze the trained readout during the test")
    p.set_defaults(func=cmd_esn_noise)

    p = esub.add_parser("anomaly-mcc", help="paper III-D / Fig. 6: spike-detection MCC heatmaps")
    _signal_args(p)
    p.add_argument("--periods", type=_ints, default=None, help="spike periods [samples] (default 10..100 step 10)")
    p.add_argument("--betas", type=_floats, default=None, help="spike amplitudes [sigma] (default 1..10)")
    p.add_argument("--noise-level", type=float, default=0.0, help="extra white noise, fraction of the signal range")
    p.set_defaults(func=cmd_anomaly_mcc)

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
    p.set_defaults(func=cmd_esn_real)

    p = esub.add_parser("sensor-faults", help="eq. (15) faults + measurement spikes: AEKF with vs without ESN gating")
    p.add_argument("--out", required=True)
    p.add_argument("--trials", type=int, default=5, help="noise seeds per method")
    p.add_argument("--methods", type=_words, default=["esn", "none"], help="comma-separated: esn, lpf, none")
    p.add_argument("--scenario", default="sensor_faults")
    p.add_argument("--duration", type=float, default=None, help="shorten the flights [s]")
    _campaign_args(p)
    p.set_defaults(func=cmd_sensor_faults)

    p = esub.add_parser("train-detector", help="train the anomaly detector on simulated flights and save it")
    p.add_argument("--out", default=None, help="output .npz (default: configs/detectors/<kind>_default.npz)")
    p.add_argument("--kind", default="esn", choices=["esn", "lpf"])
    p.add_argument("--duration-scale", type=float, default=1.0, help="shorten the training flights (tests)")
    _campaign_args(p)
    p.set_defaults(func=cmd_train_detector)


def _flight(args) -> dict:
    return {"seed": args.flight_seed, "duration_s": args.duration, "scheduler": args.scheduler,
            "progress": not args.no_progress}


def _brief(res: dict, keys) -> str:
    return json.dumps({k: res[k] for k in keys if k in res}, indent=2)


def cmd_esn_noise(args) -> int:
    from companion.experiments import anomaly_exp as ex

    res = ex.run_esn_noise(args.out, flight=_flight(args),
                           noise_levels=args.levels, repeats=args.repeats, seed=args.seed, adapt=args.adapt)
    print(_brief(res, ("kind", "esn_below_lpf_fraction", "target_roll_and_y_below_everywhere")))
    print(f"results in {args.out}")
    return 0


def cmd_anomaly_mcc(args) -> int:
    from companion.experiments import anomaly_exp as ex

    res = ex.run_anomaly_mcc(args.out, flight=_flight(args),
                             periods=args.periods, betas=args.betas, seed=args.seed,
                             noise_level=args.noise_level)
    print(_brief(res, ("kind", "esn_ge_lpf_fraction", "esn_ge_lpf_fraction_per_signal", "mean_mcc",
                       "target_esn_ge_lpf_in_70pct")))
    print(f"results in {args.out}")
    return 0


def cmd_esn_real(args) -> int:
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


def cmd_sensor_faults(args) -> int:
    from companion.experiments import sensor_faults as sf

    res = sf.run(args.out, trials=args.trials, methods=tuple(args.methods), scenario=args.scenario,
                 duration_s=args.duration, workers=args.workers, scheduler=args.scheduler,
                 progress=not args.no_progress)
    print(_brief(res, ["kind", *res["methods"], "fault_error_ratio_none_over", "target_esn_halves_fault_error"]))
    print(f"results in {args.out}")
    return 0


def cmd_train_detector(args) -> int:
    from companion.experiments import anomaly_exp as ex

    res = ex.train_detector(args.out, kind=args.kind, workers=args.workers, scheduler=args.scheduler,
                            progress=not args.no_progress, duration_scale=args.duration_scale)
    print(json.dumps(res, indent=2))
    return 0
