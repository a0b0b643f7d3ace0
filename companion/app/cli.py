"""``companion run``: fly a scenario on a live autopilot (or the bundled simulator) over MAVLink;
``companion warmup``: compile its kernels ahead of the first flight."""
from __future__ import annotations

import argparse
import json
import os
from companion.base.config import load
import sys


def register(sub) -> None:
    r = sub.add_parser("run", help="fly a scenario on a live autopilot over MAVLink (offboard)",
                       description="Fly a scenario on a live autopilot (or the bundled simulator) over MAVLink."
                       "\n\nExit status: 0 completed; 10 no heartbeat; 11 streams "
                       "missing; 12 OFFBOARD refused; 13 arming refused; 14 not ready to arm; 15 setpoint type "
                       "ignored by the autopilot; 20 pilot took over; 21 stale "
                       "telemetry failsafe; 22 estimator failsafe; 23 link lost; 24 signal; 25 disarmed "
                       "in flight; 30 internal error.",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("--connect", default=None,
                   help="pymavlink connection string (default from configs/companion.yaml: udpin:0.0.0.0:14540); "
                        "udpout:HOST:PORT, tcp:HOST:PORT, /dev/ttyACM0,921600")
    r.add_argument("--greet", default=None, metavar="HOST:PORT",
                   help="udpin only: write here until the autopilot is heard from (PX4 SITL instance N >= 10: "
                        "127.0.0.1:<14580+N>, as it sends to 14549 until a partner speaks)")
    r.add_argument("--target", default=None, metavar="SYS:COMP",
                   help="the autopilot's system and component id (default from the config: 1:1; PX4 SITL "
                        "instance N: N+1:1)")
    r.add_argument("--scenario", default="lemniscate", help="scenario YAML (path or name in configs/scenarios)")
    r.add_argument("--config", default=None, help="companion settings YAML (default configs/companion.yaml)")
    r.add_argument("--output", choices=["motors", "rates"], default=None,
                   help="motors: SET_ACTUATOR_CONTROL_TARGET (PX4 <= 1.13, sim-bridge); "
                        "rates: SET_ATTITUDE_TARGET body rates + thrust (stock PX4 >= 1.14)")
    r.add_argument("--clock", choices=["lockstep", "realtime", "auto"], default=None)
    r.add_argument("--rate", type=float, default=None, dest="rate_hz", help="control loop rate [Hz] (default 100)")
    r.add_argument("--rt-priority", type=int, default=None, help="SCHED_FIFO priority (0 = off; needs privilege)")
    r.add_argument("--busy-wait", action="store_true", default=None,
                   help="poll the link between steps without sleeping: lower latency on a core the loop "
                        "has to itself (with --pin), at the cost of that whole core; with --rt-priority it "
                        "sleeps a tenth of each period first (busy_wait_rest_ms; docs/performance.md)")
    r.add_argument("--pin", default=None, metavar="CPU[,CPU]",
                   help="run on these CPU cores only (os.sched_setaffinity), e.g. 1; with --rt-priority: "
                        "docs/performance.md")
    r.add_argument("--duration", type=float, default=None, help="fly this much of the scenario [s]")
    r.add_argument("--estimator", choices=["ekf", "aekf"], default=None)
    r.add_argument("--anomaly", choices=["esn", "lpf", "none"], default=None)
    r.add_argument("--controller", default=None, help="NMPC preset (default: the scenario's)")
    r.add_argument("--on-signal", choices=["land", "hold"], default=None,
                   help="SIGINT/SIGTERM: command AUTO.LAND (default) or AUTO.LOITER (hand back)")
    r.add_argument("--out", default=None, help="log directory (default from the config: out/companion)")
    r.add_argument("--signing-key-file", default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (64 hex digits, mode 0600; python -m companion.base.security gen FILE)")
    r.add_argument("--signing-key-env", default=None, metavar="VAR",
                   help="environment variable holding the signing key (64 hex digits)")
    r.add_argument("--kernels", choices=["auto", "aot", "jit"], default="auto",
                   help="auto (default): the ahead-of-time compiled kernels `companion warmup` built for this "
                        "code, else numba's; aot: those or exit 2; jit: numba's (docs/performance.md)")
    r.add_argument("--allow", action="append", default=[], metavar="SYS:COMP",
                   help="listen only to these senders (repeatable, * = any; default: the target autopilot)")
    r.set_defaults(func=main)

    w = sub.add_parser("warmup", help="compile the flight's kernels (at install or first start)",
                       description="Compile every kernel a live flight uses (each estimator, detector and "
                       "output) into numba's cache, then ahead of time into one extension module that "
                       "`companion run` loads without numba (needs a C compiler and the Python headers; "
                       "without them the cache still serves). Both live in ~/.cache/ftc-companion/"
                       "numba-<hash of the sources> (a new one for every change of the code), or "
                       "NUMBA_CACHE_DIR when set (set it for `companion run` too). Prints what it did as JSON.")
    w.add_argument("--controller", action="append", default=None, metavar="PRESET",
                   help="NMPC preset(s) to warm (default: the shipped scenarios' preset)")
    w.add_argument("--no-aot", action="store_true", help="numba's cache only, no ahead-of-time module")
    w.add_argument("--prune", action="store_true",
                   help="then remove the kernel caches of other versions of the code (every upgrade leaves one "
                        "behind, about 10 MB each); not with a NUMBA_CACHE_DIR of your own")
    w.set_defaults(func=warmup_main)


def warmup_main(args: argparse.Namespace) -> int:
    from companion.app.warmup import process_age_s, warm_all

    res = warm_all(args.controller)
    if not args.no_aot:
        from companion.app.aot import AotError, build

        try:
            res["aot"] = build(warm=False)
        except AotError as err:
            print(f"companion warmup: no ahead-of-time module: {err}; `companion run` will use numba's cache",
                  file=sys.stderr)
            res["aot"] = {"error": str(err)}
    if args.prune:
        from companion.base.kernel_cache import prune_other_versions

        res["pruned"] = prune_other_versions()
        for e in res["pruned"].get("errors", []):
            print(f"companion warmup --prune: could not remove {e}", file=sys.stderr)
    res["process_s"] = round(process_age_s(), 3)
    print(json.dumps(res, indent=2))
    return 0


def main(args: argparse.Namespace) -> int:
    from companion.app.aot import AotError, select

    try:  # before the core is imported: its kernels are made at import
        kernels = select(args.kernels)
    except AotError as err:
        print(f"companion run: --kernels aot: {err}", file=sys.stderr)
        return 2
    from companion.app.session import Companion

    base = load("companion", args.config)
    over = dict(connect=args.connect, output=args.output, clock=args.clock, rate_hz=args.rate_hz,
                estimator=args.estimator, anomaly=args.anomaly, rt_priority=args.rt_priority,
                busy_wait=args.busy_wait)
    seq = base.sequence.model_dump()
    if args.duration is not None:
        seq["duration_s"] = args.duration
    fs = base.failsafe.model_dump()
    if args.on_signal:
        fs["on_signal"] = args.on_signal
    sec = base.security.model_dump()
    if args.signing_key_file or args.signing_key_env:
        sec.update(signing_key_file=args.signing_key_file, signing_key_env=args.signing_key_env)
    if args.allow:
        sec["allow"] = [*sec["allow"], *args.allow]
    if args.pin is not None:
        try:
            over["cpus"] = sorted({int(v) for v in args.pin.split(",") if v.strip()})
        except ValueError:
            print(f"companion run: --pin {args.pin!r}: expected CPU numbers, e.g. 1 or 0,1", file=sys.stderr)
            return 2
        bad = [c for c in over["cpus"] if c < 0 or c >= (os.cpu_count() or 1)]
        if bad or not over["cpus"]:
            print(f"companion run: --pin {args.pin!r}: this machine has CPUs 0..{(os.cpu_count() or 1) - 1}",
                  file=sys.stderr)
            return 2
    if args.greet is not None:
        over["greet"] = args.greet
    if args.target is not None:
        sys_, _, comp = args.target.partition(":")
        if not (sys_.isdigit() and comp.isdigit()):
            print(f"companion run: --target {args.target!r}: expected SYS:COMP, e.g. 21:1", file=sys.stderr)
            return 2
        over["target"] = {"sysid": int(sys_), "compid": int(comp)}
    cfg = load("companion", args.config, sequence=seq, failsafe=fs, security=sec, **over)
    scn = load("scenario", args.scenario)
    ctrl = load("controller", args.controller) if args.controller else None
    out = args.out or cfg.log.dir
    from companion.base.security import SigningKeyError

    try:
        comp = Companion(cfg, scn, out, controller=ctrl, kernels=kernels)
    except SigningKeyError as err:
        print(f"companion run: signing key: {err}", file=sys.stderr)
        return 2
    end = comp.run()
    s = comp.result
    brief = {k: s.get(k) for k in ("end", "exit_code", "text", "flight_s", "rmse_mission_m", "ticks",
                                   "deadline_misses", "deadline_miss_rate", "fallbacks", "solve_ms", "latency_ms",
                                   "security", "startup")}
    print(json.dumps(brief, indent=2, default=str))
    print(f"logs in {out} (signals.csv, events.jsonl, link.tlog, summary.json)", file=sys.stderr)
    return end.code
