"""Long MAVLink fuzz campaign: ``python benchmarks/fuzz.py --frames 1000000 --json``.

``--target sim`` (default): the bundled simulator runs as a process (real-time clock); a hover
pilot (sim_bridge.pilot.HoverPilot) flies it to 2 m in OFFBOARD; the fuzz stream
(sim_bridge.fuzz.FuzzGenerator, profile ``to_autopilot``: frames impersonate the companion,
255/190) goes to the simulator's port from another socket. Printed: frames sent, crashes, hangs,
whether the flight continued, loop rate (ATTITUDE rate seen by the pilot; nominal 100 Hz),
``nan_setpoints_seen`` (the simulator's count of received setpoints with a NaN/inf field: here the
fuzzer's own, all of which must have been dropped) and the simulator's counters.

``--target companion``: ``companion run`` against a simulator (real time by default, so the loop
rate is the 100 Hz control rate; ``--clock lockstep`` measures steps per wall second), with the fuzz
stream (profile ``to_companion``: telemetry with NaN/inf/extreme values impersonating the
autopilot, 1/1, unsigned) injected into the companion's port from takeoff on; the flight must go
on and complete (landed, disarmed, exit 0). Here ``nan_setpoints_seen`` counts NaN setpoints the
*companion* sent to the simulator (target: 0). ``--signing``: both signed, the fuzzer keyless.

    python benchmarks/fuzz.py --target companion --frames 1000000 --json

``--pause S`` (companion target): the companion process is stopped for S wall seconds, five times
two seconds apart (``--pauses``, ``--pause-every``), as a board's other work, a storage write or
the OS can stop it; ``--frames 0`` flies without the fuzz stream:

    python benchmarks/fuzz.py --target companion --frames 0 --mission-s 25 --pause 0.2 --scenario hover_realistic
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

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from companion.base.net import free_udp_port  # noqa: E402
from sim_bridge.fuzz import FuzzGenerator, FuzzSender, run_sim_campaign  # noqa: E402
from sim_bridge.process import stop_process  # noqa: E402


class TargetNotAvailable(RuntimeError):
    pass


def _excursions(comp_out: Path) -> dict:
    """The largest measured tilt and distance from the reference in the companion's mission phase
    (its log: the measurements it received, noise included)."""
    import numpy as np

    from companion.app.logs import PHASE_CODES, read_log

    log = read_log(comp_out / "signals.csv")
    m = log["phase"] == PHASE_CODES["mission"]
    if not m.any():
        return {}
    tilt = np.nanmax(np.maximum(np.abs(log["y_phi"][m]), np.abs(log["y_theta"][m])))
    h = np.hypot(log["y_x"][m] - log["ref_x"][m], log["y_y"][m] - log["ref_y"][m])
    v = np.abs(log["y_z"][m] - log["ref_z"][m])
    return {"max_tilt_rad": round(float(tilt), 3), "max_horizontal_error_m": round(float(np.nanmax(h)), 3),
            "max_vertical_error_m": round(float(np.nanmax(v)), 3)}


def _pauser(pid: int, stop_s: float, count: int, every_s: float, alive, done: list) -> None:
    """SIGSTOP the process for ``stop_s`` wall seconds, ``count`` times, one every ``every_s``."""
    import signal

    for _ in range(count):
        time.sleep(max(0.0, every_s - stop_s))
        if not alive():
            return
        try:
            os.kill(pid, signal.SIGSTOP)
            try:
                time.sleep(stop_s)
            finally:
                os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:  # it exited meanwhile
            return
        done.append(round(stop_s, 3))


def run_companion_campaign(frames: int, seed: int, rate: float, scenario: str = "app_hover",
                           clock: str = "lockstep", signing: bool = False, duration_s: float | None = None,
                           log=print, hang_s: float = 2.5, sim_fallback_s: float | None = None,
                           pause: tuple[float, int, float] | None = None, plant: str | None = None) -> dict:
    """Fuzz ``companion run``'s MAVLink input while it flies the simulator.

    Both are child processes on loopback; the fuzz stream goes from a third socket into the
    companion's port from takeoff on, until ``frames`` are sent or the companion exits. The
    mission lasts ``duration_s`` simulated seconds (default: long enough to outlast the fuzzing at
    the lockstep speed of this machine), then the companion lands and exits; ``flight_completed``
    is that exit (0, COMPLETED). Crash: the companion died on a signal or exited with an internal
    error (30); hang: its signal log stopped growing for ``hang_s`` (2.5 s) while it was alive and flying, or it
    did not exit in time. ``nan_setpoints_seen`` is the simulator's count of received setpoints
    with a NaN/inf field (``--stats-json nonfinite_setpoints``): here only the companion sends
    setpoints, target 0. ``loop`` gives the control steps per wall second before and during the
    fuzzing (lockstep: the simulator advances one step per setpoint, so this is the loop rate) and
    the companion's steps without fresh telemetry. ``command_timing``: when each command acted on
    the plant (:func:`companion.demo.command_timing`; one lag for all: none acted late).
    ``signing``: both sides signed, the fuzzer has no key (its frames then die at the signature
    check, heartbeats excepted). ``sim_fallback_s``: the simulator's ``--fallback`` (lockstep: wall
    seconds without setpoints before its plant steps on its own; default its own 0.05 s). A busy
    machine can stall the companion longer than 0.05 s, and the plant's own steps in that gap take
    the held command (some commands then act late or never), so a check of command timing needs it
    longer than the stalls it may meet.

    ``frames`` 0: no fuzzing, the flight alone (give ``duration_s``). ``pause`` (seconds, count,
    every): stop the companion process (SIGSTOP, then SIGCONT) for that many wall seconds, that many
    times, one every ``every`` seconds from 1.5 s after takeoff on, as a board's other work, a
    storage write or the OS can; ``excursions`` then says how far the vehicle went (the largest
    measured tilt and distance from the reference in the mission). ``plant``: what the simulator
    flies (default: the scenario's ``plant.preset``, the paper plant without one).
    """
    try:
        import companion.app  # noqa: F401
    except ImportError as err:
        raise TargetNotAvailable(f"--target companion: companion.app cannot be imported ({err}); use --target sim") from None
    from companion.app.logs import read_events
    from companion.base.security import generate_key_file
    from sim_bridge.peer import Client

    comp_port, gcs_port = free_udp_port(), free_udp_port()
    tmp = Path(tempfile.mkdtemp(prefix="fuzz_companion_"))
    stats_path = tmp / "sim_stats.json"
    fuzz_s = frames / rate
    if duration_s is None:  # lockstep runs up to ~8x faster than real time on an idle machine, ~7x under the fuzz
        duration_s = 8.0 * (fuzz_s + 2.5) + 5.0 if clock == "lockstep" else fuzz_s + 10.0
    env = dict(os.environ, PYTHONPATH=str(REPO))
    if plant is None:
        from companion.base.config import load

        plant = load("scenario", scenario).plant.preset
    sec = []
    if signing:
        key_path = tmp / "mav.key"
        generate_key_file(key_path)
        sec = ["--signing-key-file", str(key_path)]
    sim = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--clock", clock, "--seed", str(seed),
                            "--link", f"udpout:127.0.0.1:{comp_port}", "--bind", "0",
                            "--gcs", f"udpout:127.0.0.1:{gcs_port}", "--gcs-bind", "0",
                            "--stats-json", str(stats_path), "--ground-truth", str(tmp / "gt.csv"), *sec,
                            *(["--fallback", f"{sim_fallback_s:g}"] if sim_fallback_s is not None else []),
                            *(["--plant", plant] if plant else [])],
                           cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=open(tmp / "sim_stderr.txt", "w"),
                           start_new_session=True)
    key = bytes.fromhex((tmp / "mav.key").read_text()) if signing else None
    gcs = Client(f"udpin:127.0.0.1:{gcs_port}", sysid=254, compid=190, signing_key=key)
    comp_out = tmp / "companion"
    comp = subprocess.Popen([sys.executable, "-m", "companion", "run", "--connect", f"udpin:127.0.0.1:{comp_port}",
                             "--scenario", scenario, "--clock", clock, "--duration", f"{duration_s:g}",
                             "--out", str(comp_out), *sec],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=open(tmp / "companion_stderr.txt", "w"),
                            text=True, start_new_session=True)
    res = {"target": "companion", "frames_requested": frames, "seed": seed, "scenario": scenario, "clock": clock,
           "plant": plant or "paper", "signing": signing, "mission_s": duration_s, "logs": str(tmp)}
    sig_path = comp_out / "signals.csv"
    watch = {"size": 0, "t_grow": time.monotonic(), "max_stall_s": 0.0, "hang": False}

    def rows_growing() -> None:
        now = time.monotonic()
        try:
            size = sig_path.stat().st_size
        except OSError:
            size = 0
        if size != watch["size"]:
            watch["size"], watch["t_grow"] = size, now
        stall = now - watch["t_grow"]
        watch["max_stall_s"] = max(watch["max_stall_s"], stall)
        if stall > hang_s and comp.poll() is None:
            watch["hang"] = True

    def ticks() -> int:
        try:
            return max(0, sig_path.read_bytes().count(b"\n") - 1)
        except OSError:
            return 0

    out = ""
    try:
        t_end = time.monotonic() + 90.0
        while time.monotonic() < t_end and comp.poll() is None:
            if any(e.get("event") == "takeoff" for e in read_events(comp_out)):
                break
            time.sleep(0.1)
        else:
            raise RuntimeError(f"the companion never took off (logs in {tmp})")
        time.sleep(0.5)
        k0, t0 = ticks(), time.monotonic()
        time.sleep(1.0)
        k1, t1 = ticks(), time.monotonic()
        log(f"companion flying; fuzzing {frames} frames at {rate:g}/s into its port {comp_port}")
        sender = FuzzSender(("127.0.0.1", comp_port), FuzzGenerator(seed, profile="to_companion"), rate)
        stop_watch = {"stop": False}

        def watcher():
            while not stop_watch["stop"]:
                rows_growing()
                time.sleep(0.25)

        import threading
        th = threading.Thread(target=watcher, daemon=True)
        th.start()
        paused: list = []
        if pause is not None:
            threading.Thread(target=_pauser, args=(comp.pid, *pause, lambda: comp.poll() is None, paused),
                             daemon=True).start()
        res["fuzz"] = sender.run(frames, max_wall_s=fuzz_s * 3 + 60, should_stop=lambda: comp.poll() is not None)
        sender.close()
        k2, t2 = ticks(), time.monotonic()
        res["flight_continued"] = comp.poll() is None  # still flying when the last frame went out
        res["all_frames_sent"] = res["fuzz"]["datagrams_sent"] >= frames
        try:
            out, _ = comp.communicate(timeout=duration_s * 3 + 120)
        except subprocess.TimeoutExpired:
            watch["hang"] = True
            comp.kill()
            out, _ = comp.communicate(timeout=10)
        stop_watch["stop"] = True
        th.join(timeout=2)
        res["loop"] = {"steps_per_s_before": round((k1 - k0) / (t1 - t0), 1),
                       "steps_per_s_during": round((k2 - k1) / max(1e-9, t2 - t1), 1),
                       "longest_log_stall_s": round(watch["max_stall_s"], 2)}
    finally:
        for p in (comp, sim):
            stop_process(p, grace=15.0)
        gcs.close()
    summary = json.loads((comp_out / "summary.json").read_text()) if (comp_out / "summary.json").exists() else {}
    stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    rc = comp.returncode
    res.update({
        "frames_sent": res.get("fuzz", {}).get("datagrams_sent", 0),
        "crashes": int(rc is None or rc < 0 or rc == 30),
        "hangs": int(watch["hang"]),
        "companion_exit_code": rc,
        "end": summary.get("end"),
        "flight_completed": rc == 0 and summary.get("end") == "COMPLETED",
        "rmse_mission_m": summary.get("rmse_mission_m"),
        "nan_setpoints_seen": stats.get("nonfinite_setpoints", 0),
        "companion": {k: summary.get(k) for k in ("ticks", "timeout_ticks", "fallbacks", "deadline_misses",
                                                  "setpoints", "heartbeats_mismatched", "solve_ms", "measurement",
                                                  "link", "security")},
        "sim_counters": {k: v for k, v in stats.items() if not k.startswith("dropped_")},
    })
    res["loop"]["timeout_ticks"] = summary.get("timeout_ticks")
    if pause is not None:
        res["pauses"] = {"stop_s": pause[0], "requested": pause[1], "every_s": pause[2], "done": len(paused)}
        res["excursions"] = _excursions(comp_out) if (comp_out / "signals.csv").exists() else {}
    from companion.demo import flight_command_timing

    res["command_timing"] = flight_command_timing(comp_out / "signals.csv", tmp / "gt.csv")
    res["ok"] = bool(res["crashes"] == 0 and res["hangs"] == 0 and res["nan_setpoints_seen"] == 0
                     and res["flight_continued"] and res["flight_completed"])
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=1_000_000, help="datagrams to send (default 1,000,000)")
    p.add_argument("--target", choices=["sim", "companion"], default="sim")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rate", type=float, default=5000.0, help="datagrams per second (floods 5x faster)")
    p.add_argument("--signing", action="store_true", help="signing on (simulator; companion target: both), "
                   "the fuzzer has no key")
    p.add_argument("--scenario", default="app_hover", help="companion target: scenario to fly")
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="realtime",
                   help="companion target: clocks (realtime: the 100 Hz loop whose rate is the target; lockstep: "
                        "steps per wall second are then bounded by the CPU the flood leaves)")
    p.add_argument("--mission-s", type=float, default=None,
                   help="companion target: mission length [simulated s] (default: outlasts the fuzzing)")
    p.add_argument("--sim-fallback", type=float, default=None,
                   help="companion target, lockstep: the simulator's --fallback [wall s] (default its own)")
    p.add_argument("--plant", default=None, help="companion target: what the simulator flies (paper, matched, "
                   "realistic; default: the scenario's plant.preset)")
    p.add_argument("--pause", type=float, default=None, metavar="S",
                   help="companion target: stop the companion process for S wall seconds (SIGSTOP) --pauses "
                        "times, one every --pause-every s, from 1.5 s after takeoff; reports the excursions")
    p.add_argument("--pauses", type=int, default=5)
    p.add_argument("--pause-every", type=float, default=2.0)
    p.add_argument("--json", action="store_true", help="print the result as JSON (default: also JSON)")
    a = p.parse_args(argv)
    if a.pause is not None:
        if a.target != "companion":
            p.error("--pause needs --target companion")
        if not 0.0 < a.pause <= 5.0 or not 1 <= a.pauses <= 1000 or not a.pause < a.pause_every <= 600.0:
            p.error(f"--pause must be in (0, 5] s, --pauses in 1..1000 and --pause-every longer than the "
                    f"pause and at most 600 s, got {a.pause:g}, {a.pauses}, {a.pause_every:g}")
    if a.frames == 0 and (a.target != "companion" or a.mission_s is None):
        p.error("--frames 0 (no fuzzing) needs --target companion and --mission-s")
    if not (a.frames == 0 or 1 <= a.frames <= 50_000_000):
        p.error("--frames must be in 1..50,000,000 (or 0 with --target companion: the flight alone)")
    if not 10 <= a.rate <= 100_000:
        p.error("--rate must be in 10..100,000")
    if a.sim_fallback is not None and not 0.0 < a.sim_fallback <= 5.0:  # sim-bridge's own range
        p.error(f"--sim-fallback must be in (0, 5] wall seconds, got {a.sim_fallback:g}")
    log = lambda *m: print("[fuzz]", *m, file=sys.stderr, flush=True)  # noqa: E731
    t0 = time.monotonic()
    try:
        if a.target == "sim":
            res = run_sim_campaign(a.frames, a.seed, a.rate, signing=a.signing,
                                   max_wall_s=a.frames / a.rate * 3 + 120, log=log)
        else:
            pause = (a.pause, a.pauses, a.pause_every) if a.pause is not None else None
            res = run_companion_campaign(a.frames, a.seed, a.rate, a.scenario, a.clock, a.signing, a.mission_s,
                                         log=log, sim_fallback_s=a.sim_fallback, pause=pause, plant=a.plant)
    except TargetNotAvailable as err:
        print(f"benchmarks/fuzz.py: {err}", file=sys.stderr)
        return 2
    res["wall_s"] = round(time.monotonic() - t0, 1)
    res.pop("sim_stderr_tail", None)
    print(json.dumps(res, indent=2, default=str))
    ok = res.get("crashes") == 0 and res.get("hangs") == 0 and res.get("flight_continued") and \
        res.get("ok", True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
