"""Long MAVLink fuzz campaign (issue 7): ``python benchmarks/fuzz.py --frames 1000000 --json``.

``--target sim`` (default): the bundled simulator runs as a process (real-time clock); a hover
pilot (sim_bridge.testing.HoverPilot) flies it to 2 m in OFFBOARD; the fuzz stream
(sim_bridge.fuzz.FuzzGenerator, profile ``to_autopilot``: frames impersonate the companion,
255/190) goes to the simulator's port from another socket. Printed: frames sent, crashes, hangs,
whether the flight continued, loop rate (ATTITUDE rate seen by the pilot; nominal 100 Hz),
``nan_setpoints_seen`` (the simulator's count of received setpoints with a NaN/inf field: here the
fuzzer's own, all of which must have been dropped) and the simulator's counters.

``--target companion``: ``companion run`` against a simulator, with the fuzz stream (profile
``to_companion``: telemetry with NaN/inf/extreme values impersonating the autopilot, 1/1) injected
into the companion's port. Raises a clear error if ``companion.app`` cannot be imported. Here
``nan_setpoints_seen`` counts NaN setpoints the *companion* sent to the simulator (target: 0).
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

from sim_bridge.fuzz import FuzzGenerator, FuzzSender, _free_port, run_sim_campaign  # noqa: E402


class TargetNotAvailable(RuntimeError):
    pass


def run_companion_campaign(frames: int, seed: int, rate: float, scenario: str = "hover",
                           log=print) -> dict:
    """Fuzz ``companion run``'s MAVLink input while it flies the simulator (real-time clocks)."""
    try:
        import companion.app  # noqa: F401
    except ImportError as err:
        raise TargetNotAvailable(f"--target companion: not available yet (companion.app cannot be imported: "
                                 f"{err}); use --target sim") from None
    from sim_bridge.testing import Client

    comp_port, gcs_port = _free_port(), _free_port()
    tmp = Path(tempfile.mkdtemp(prefix="fuzz_companion_"))
    stats_path = tmp / "sim_stats.json"
    fuzz_s = frames / rate
    duration = fuzz_s + 25.0
    env = dict(os.environ, PYTHONPATH=str(REPO))
    sim = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--clock", "realtime", "--seed", str(seed),
                            "--link", f"udpout:127.0.0.1:{comp_port}", "--bind", "0",
                            "--gcs", f"udpout:127.0.0.1:{gcs_port}", "--gcs-bind", "0",
                            "--stats-json", str(stats_path), "--duration", str(duration + 120)],
                           env=env, stdout=subprocess.DEVNULL, stderr=open(tmp / "sim_stderr.txt", "w"))
    gcs = Client(f"udpin:127.0.0.1:{gcs_port}", sysid=254, compid=190)
    comp = subprocess.Popen([sys.executable, "-m", "companion", "run", "--connect", f"udpin:127.0.0.1:{comp_port}",
                             "--scenario", scenario, "--clock", "realtime", "--duration", str(duration),
                             "--out", str(tmp / "companion")],
                            env=env, stdout=subprocess.PIPE, stderr=open(tmp / "companion_stderr.txt", "w"),
                            text=True)
    res = {"target": "companion", "frames_requested": frames, "seed": seed, "scenario": scenario, "logs": str(tmp)}
    state = {"armed": False, "offboard": False, "failsafe": False, "att": 0}

    def watch(until: float, stop_when=None) -> None:
        while time.monotonic() < until and comp.poll() is None:
            m = gcs.recv({"HEARTBEAT", "ATTITUDE"}, timeout=0.2)
            if m is None:
                continue
            if m.get_type() == "ATTITUDE":
                state["att"] += 1
            elif m.get_srcComponent() == 1:
                state["armed"] = bool(m.base_mode & 128)
                state["offboard"] = m.custom_mode == 6 << 16
                state["failsafe"] |= state["armed"] and m.system_status == 5
            if stop_when is not None and stop_when():
                return

    try:
        watch(time.monotonic() + 60.0, lambda: state["armed"] and state["offboard"])
        res["offboard_reached"] = state["armed"] and state["offboard"]
        if not res["offboard_reached"]:
            raise RuntimeError("the companion never took the vehicle into OFFBOARD (see logs in %s)" % tmp)
        time.sleep(3.0)
        log(f"companion flying; fuzzing {frames} frames at {rate:g}/s into its port {comp_port}")
        sender = FuzzSender(("127.0.0.1", comp_port), FuzzGenerator(seed, profile="to_companion"), rate)
        state["att"], t0 = 0, time.monotonic()
        res["fuzz"] = sender.run(frames, max_wall_s=fuzz_s * 3 + 60,
                                 should_stop=lambda: comp.poll() is not None)
        sender.close()
        watch(time.monotonic() + 1.0)
        res["flight_continued"] = bool(comp.poll() is None and state["armed"] and state["offboard"]
                                       and not state["failsafe"])
        res["attitude_rate_hz"] = round(state["att"] / (time.monotonic() - t0), 1)
        try:
            out, _ = comp.communicate(timeout=duration + 60)
            res["hangs"] = 0
        except subprocess.TimeoutExpired:
            res["hangs"] = 1
            comp.kill()
            out, _ = comp.communicate(timeout=10)
    finally:
        for p in (comp, sim):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
        gcs.close()
    try:
        summary = json.loads(out[out.index("{"):]) if out and "{" in out else {}
    except ValueError:
        summary = {}
    stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    res.update({
        "frames_sent": res.get("fuzz", {}).get("datagrams_sent", 0),
        "crashes": int(comp.returncode is None or comp.returncode < 0),
        "companion_exit_code": comp.returncode,
        "loop_rate": {"ticks": summary.get("ticks"), "deadline_miss_rate": summary.get("deadline_miss_rate")},
        "companion_summary": summary,
        "nan_setpoints_seen": stats.get("nonfinite_setpoints", 0),
        "sim_counters": {k: v for k, v in stats.items() if not k.startswith("dropped_")},
    })
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=1_000_000, help="datagrams to send (default 1,000,000)")
    p.add_argument("--target", choices=["sim", "companion"], default="sim")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rate", type=float, default=5000.0, help="datagrams per second (floods 5x faster)")
    p.add_argument("--signing", action="store_true", help="sim target: signing on (the fuzzer has no key)")
    p.add_argument("--scenario", default="hover", help="companion target: scenario to fly")
    p.add_argument("--json", action="store_true", help="print the result as JSON (default: also JSON)")
    a = p.parse_args(argv)
    if not 1 <= a.frames <= 50_000_000:
        p.error("--frames must be in 1..50,000,000")
    if not 10 <= a.rate <= 100_000:
        p.error("--rate must be in 10..100,000")
    log = lambda *m: print("[fuzz]", *m, file=sys.stderr, flush=True)  # noqa: E731
    t0 = time.monotonic()
    try:
        if a.target == "sim":
            res = run_sim_campaign(a.frames, a.seed, a.rate, signing=a.signing,
                                   max_wall_s=a.frames / a.rate * 3 + 120, log=log)
        else:
            res = run_companion_campaign(a.frames, a.seed, a.rate, a.scenario, log=log)
    except TargetNotAvailable as err:
        print(f"benchmarks/fuzz.py: {err}", file=sys.stderr)
        return 2
    res["wall_s"] = round(time.monotonic() - t0, 1)
    res.pop("sim_stderr_tail", None)
    print(json.dumps(res, indent=2, default=str))
    ok = res.get("crashes") == 0 and res.get("hangs") == 0 and res.get("flight_continued")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
