"""``sim-bridge``: a MAVLink hexacopter that behaves like PX4 to a companion, MAVSDK or a GCS."""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys

from companion.base.config import ConfigError, load
from companion.base.security import SigningKeyError
from companion.base.threads import one_blas_thread
from sim_bridge.link import LinkError, Tlog, VehicleLink
from sim_bridge.params import PARAM_DEFS
from sim_bridge.settings import LinkConfig
from sim_bridge.simulator import Simulator, try_realtime_priority

log = logging.getLogger("sim_bridge")

EPILOG = """\
connection strings (pymavlink):
  udpout:HOST:PORT     send to HOST:PORT, receive replies on the bound port (--bind); PX4 SITL
                       style default: udpout:127.0.0.1:14540 bound to 14580, so a companion uses
                       udpin:0.0.0.0:14540 and MAVSDK udpin://0.0.0.0:14540
  udpin:HOST:PORT      listen; answer whoever sends
  tcp:HOST:PORT        connect to a TCP server;   tcpin:HOST:PORT  listen for one TCP client
  /dev/ttyUSB0,921600  serial device and baud rate (a pty works)

clocks:
  lockstep   each setpoint (SET_ACTUATOR_CONTROL_TARGET / SET_ATTITUDE_TARGET) advances physics
             by --dt and the telemetry for the new state goes out; without setpoints for
             --fallback seconds the clock follows the wall (disarmed on the ground: telemetry
             only, the plant stands still). Deterministic for a seed and a deterministic client.
  realtime   physics at 1/--dt Hz on the wall clock; setpoints are held between arrivals.

setpoints: SET_ACTUATOR_CONTROL_TARGET group 0, controls 0..5 in 0..1 -> thrust curve
  (THR_MDL_FAC, SIM_THR_MIN_N, SIM_THR_MAX_N; default linear 0..8 N) = MAVSDK set_actuator_control;
  SET_ATTITUDE_TARGET body rates (and/or attitude) + thrust 0..1 through the simulator's rate
  controller and allocation (what stock PX4 >= 1.14 accepts). NaN/inf/out of range: dropped, counted.

parameters (PARAM protocol; set at start with --param NAME=VALUE):
""" + "\n".join(f"  {d.name:<17}{d.default:<7g}{d.doc}" for d in PARAM_DEFS) + """

who may command (docs/reliability.md):
  --signing-key-file F / --signing-key-env VAR   MAVLink 2 signing on every link: outgoing frames
             signed, incoming frames without a valid signature dropped and counted, except
             HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE, COLLISION (as PX4). The key file holds 64 hex
             digits or 32 raw bytes and must be mode 0600 (python -m companion.base.security gen F).
  --allow SYS:COMP   listen only to these senders (repeatable, * = any).
  In OFFBOARD only the sender that took offboard control may send setpoints; others are counted
  (foreign_setpoints) and ignored. Counters: --stats-json FILE at exit, and the log.

examples:
  sim-bridge                                  # PX4 SITL ports, lockstep, GCS link to 14550
  sim-bridge --clock realtime --scenario sim_motor_fault.yaml --ground-truth gt.csv --tlog sim.tlog
  sim-bridge --link /dev/ttyUSB0,921600 --no-gcs
  sim-bridge --replay flight.ulg --ground-truth replay.csv   # a recorded flight, open loop
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sim-bridge", description=__doc__, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="settings YAML (default configs/sim_bridge.yaml)")
    p.add_argument("--link", help="onboard (companion) link connection string (default udpout:127.0.0.1:14540)")
    p.add_argument("--bind", type=int, help="local UDP port of a udpout: onboard link (default 14580; 0 = any)")
    p.add_argument("--gcs", help="ground-station link connection string (default udpout:127.0.0.1:14550)")
    p.add_argument("--gcs-bind", type=int, help="local UDP port of a udpout: GCS link (default 18570; 0 = any)")
    p.add_argument("--no-gcs", action="store_true", help="no ground-station link")
    p.add_argument("--extra-link", action="append", default=[], metavar="URL",
                   help="another link with the onboard stream profile (repeatable)")
    p.add_argument("--clock", choices=["lockstep", "realtime"], help="clock mode (default lockstep)")
    p.add_argument("--dt", type=float, help="physics step [s] (default 0.01)")
    p.add_argument("--fallback", type=float, help="lockstep: wall seconds without setpoints before "
                   "the clock follows the wall (default 0.05)")
    p.add_argument("--seed", type=int, help="random seed (default: the scenario's, else 0)")
    p.add_argument("--vehicle", help="vehicle YAML (default hexacopter.yaml)")
    p.add_argument("--scenario", help="scenario YAML: actuator fault schedule and sensor faults")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="set a parameter")
    p.add_argument("--rate", action="append", default=[], metavar="MSG=HZ",
                   help="default stream rate, e.g. ATTITUDE=250 (0 = off)")
    p.add_argument("--ground-truth", metavar="CSV", help="write the true state after every physics step")
    p.add_argument("--tlog", metavar="FILE", help="write a .tlog of all links")
    p.add_argument("--rt-priority", type=int, default=0, metavar="N",
                   help="realtime clock: run with SCHED_FIFO priority N (needs privilege; 0 = off)")
    p.add_argument("--signing-key-file", metavar="FILE", help="MAVLink 2 signing key file (mode 0600)")
    p.add_argument("--signing-key-env", metavar="VAR", help="environment variable holding the signing key")
    p.add_argument("--allow", action="append", default=[], metavar="SYS:COMP",
                   help="sender allowlist entry (repeatable; * = any; default: everyone)")
    p.add_argument("--stats-json", metavar="FILE", help="write the counters (Simulator.stats) as JSON at exit")
    p.add_argument("--replay", metavar="FILE.ulg",
                   help="open loop: stream a recorded PX4 flight log's attitude and position instead of the "
                        "simulated plant (setpoints are received and logged, not flown; sim_bridge/replay.py)")
    p.add_argument("--duration", type=float, help="stop after this many wall seconds")
    g = p.add_argument_group("PX4's simulator (--px4-sim): real PX4 flies the rotor-level plant (docs/sim_bridge.md)")
    g.add_argument("--px4-sim", action="store_true",
                   help="be PX4's external simulator (simulator_mavlink: HIL_SENSOR, HIL_GPS, HIL_STATE_QUATERNION "
                        "out, HIL_ACTUATOR_CONTROLS in) instead of a PX4-like vehicle")
    g.add_argument("--instance", type=int, default=0, metavar="N",
                   help="PX4 SITL instance: listen on TCP 4560+N (default 0)")
    g.add_argument("--px4-link", metavar="URL",
                   help="tcpin:HOST:PORT (default tcpin:127.0.0.1:4560+N) or a serial device /dev/...,BAUD (HITL)")
    g.add_argument("--plant", default=None, metavar="NAME",
                   help="what flies: a plant preset (configs/plants: matched, realistic; or a path) or, without "
                        "--px4-sim, also paper (the controller's own equations); default: with --px4-sim "
                        "realistic, else the scenario's plant.preset (paper without one)")
    g.add_argument("--wind", metavar="calm|N,E,D",
                   help="replace the preset's wind: calm (none), or a mean wind in NED [m/s] (turbulence kept)")
    g.add_argument("--px4-connect-timeout", type=float, default=120.0, metavar="S",
                   help="give up when PX4 has not connected within S seconds (default 120)")
    g.add_argument("--px4-realtime", action="store_true",
                   help="step on the wall clock and hold PX4's newest command (PX4 built without lockstep, HITL)")
    g.add_argument("--px4-timing-log", metavar="FILE",
                   help="CSV of wall times (seconds since the epoch, the clock of the companion's tlog): a 'step' "
                        "row per plant step (its plant time) and an 'rx' row per HIL_ACTUATOR_CONTROLS received "
                        "(its six controls), for measuring the latency of the command and telemetry paths")
    g.add_argument("--speed", type=float, metavar="X",
                   help="lockstep: run at X times real time (default 1, so a real-time companion keeps up; "
                        "0 = as fast as PX4 answers)")
    g.add_argument("--fast-boot", type=float, metavar="S",
                   help="lockstep: as fast as PX4 answers until plant time S (PX4's boot and estimator settling)")
    g.add_argument("--motor-map", metavar="I,I,...",
                   help="plant rotor (1-based) driven by each PX4 output, e.g. 1,2,3,4,5,6 (the default)")
    g.add_argument("--home", metavar="LAT,LON,ALT", help="home location (default 47.397742,8.545594,488)")
    g.add_argument("--mag", metavar="DECL,INCL,GAUSS",
                   help="Earth field at home: declination and inclination [deg], strength [gauss] "
                        "(default 3.3,63.15,0.482: PX4's model at the default home)")
    p.add_argument("-v", "--verbose", action="count", default=0, help="-v info, -vv debug")
    return p


def _pairs(items, what):
    out = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep:
            raise ConfigError(f"--{what} {it!r}: expected NAME=VALUE")
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise ConfigError(f"--{what} {it!r}: {v!r} is not a number") from None
    return out


def make_simulator(args) -> Simulator:
    base = load("sim_bridge", args.config)
    over: dict = {"clock": args.clock, "dt_s": args.dt, "lockstep_fallback_s": args.fallback,
                  "seed": args.seed, "vehicle": args.vehicle, "scenario": args.scenario,
                  "plant": args.plant}
    if args.link or args.bind is not None:
        over["onboard"] = LinkConfig(url=args.link or base.onboard.url,
                                     bind_port=args.bind if args.bind is not None else
                                     (base.onboard.bind_port if not args.link else None))
    if args.no_gcs:
        over["gcs"] = None
    elif args.gcs or args.gcs_bind is not None:
        g = base.gcs or LinkConfig(url="udpout:127.0.0.1:14550", profile="normal")
        over["gcs"] = LinkConfig(url=args.gcs or g.url, profile="normal",
                                 bind_port=args.gcs_bind if args.gcs_bind is not None else
                                 (g.bind_port if not args.gcs else None))
    if args.extra_link:
        over["extra_links"] = [*base.extra_links, *[LinkConfig(url=u) for u in args.extra_link]]
    if args.param:
        over["params"] = {**base.params, **_pairs(args.param, "param")}
    if args.signing_key_file or args.signing_key_env or args.allow:
        sec = base.security.model_dump()
        if args.signing_key_file or args.signing_key_env:
            sec.update(signing_key_file=args.signing_key_file, signing_key_env=args.signing_key_env)
        if args.allow:
            sec["allow"] = [*sec["allow"], *args.allow]
        over["security"] = sec
    if args.rate:
        over["stream_rates_hz"] = {**base.stream_rates_hz, **_pairs(args.rate, "rate")}
    data = base.model_dump()
    data.update({k: (v.model_dump() if hasattr(v, "model_dump") else
                     [x.model_dump() for x in v] if isinstance(v, list) else v)
                 for k, v in over.items() if v is not None or k == "gcs"})
    from companion.base.config import validate
    from sim_bridge.settings import SimBridgeConfig
    try:
        settings = validate(SimBridgeConfig, data, args.config or "sim-bridge options")
    except ValueError as err:
        raise ConfigError(str(err)) from None
    vehicle = load("vehicle", settings.vehicle)
    scenario = load("scenario", settings.scenario) if settings.scenario else None
    tlog = Tlog(args.tlog) if args.tlog else None
    links = []
    bind0 = lambda b: None if b is None or b == 0 else b  # noqa: E731
    specs = [("onboard", settings.onboard)] + ([("gcs", settings.gcs)] if settings.gcs else []) + \
            [(f"extra{i}", lc) for i, lc in enumerate(settings.extra_links)]
    for name, lc in specs:
        links.append(VehicleLink(name, lc.url, bind0(lc.bind_port), lc.profile, tlog))
    try:
        sim = Simulator(settings, vehicle, scenario, links, ground_truth_path=args.ground_truth)
    except SigningKeyError as err:
        raise ConfigError(f"signing key: {err}") from None
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if args.replay:
        from companion.sources.ulog import ULogError
        from sim_bridge.replay import attach

        try:
            attach(sim, args.replay)
        except ULogError as err:
            sim.close()
            raise ConfigError(f"--replay: {err}") from None
    return sim


def write_stats(sim: Simulator, path) -> None:
    with open(path, "w") as fh:
        json.dump(sim.stats(), fh, indent=1, sort_keys=True, default=str)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    level = logging.WARNING if args.verbose == 0 else logging.INFO if args.verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    blas = one_blas_thread()
    logging.getLogger(__name__).debug("BLAS threads: %s", blas)
    if args.px4_sim:
        from sim_bridge.px4sim import main as px4sim_main

        args.plant = args.plant or "realistic"
        return px4sim_main(args)
    try:
        sim = make_simulator(args)
    except (ConfigError, LinkError) as err:
        print(f"sim-bridge: {err}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: sim.stop())
    if args.rt_priority > 0:
        try_realtime_priority(args.rt_priority)
    try:
        sim.run(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
        if args.stats_json:
            write_stats(sim, args.stats_json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
