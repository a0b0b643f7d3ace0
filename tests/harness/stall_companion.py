"""``companion`` that stalls inside chosen control steps, between the telemetry that triggered
the step and its setpoint: ``python tests/harness/stall_companion.py --stall-at T1,T2 --stall-s S
run ARGS...``.

A board's other work, a storage write or the OS can stop the companion for a few hundred
milliseconds at any instant. Stopped between its ATTITUDE and its setpoint, the step's command
is written S seconds late, and the autopilot holds the command before it meanwhile. Here the
pipeline's ``command`` sleeps S wall seconds (once per time listed, in the first step at or after
each flight time T), so the late setpoint is exercised end to end in the normal ``companion run``
(:func:`companion.cli.main`), its own process. Test-only: it does not ship in the package.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from companion.app import session  # noqa: E402
from companion.cli import main  # noqa: E402


def with_stalls(times: list[float], stall_s: float) -> type:
    """The live Companion whose pipeline's ``command`` sleeps ``stall_s`` once at each of ``times``
    (flight time ``t`` of the step)."""

    class StallCompanion(session.Companion):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            pending = sorted(times)
            command = self.pipe.command

            def stalling(t, *a, **kw):
                out = command(t, *a, **kw)
                if pending and self.t >= pending[0]:
                    pending.pop(0)
                    time.sleep(stall_s)
                return out

            self.pipe.command = stalling

    return StallCompanion


def run(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="stall_companion", description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--stall-at", required=True, metavar="T1,T2,...",
                    help="flight times [s] of the steps that stall")
    ap.add_argument("--stall-s", type=float, required=True, metavar="S", help="how long each stall lasts [wall s]")
    args, rest = ap.parse_known_args(argv)
    session.Companion = with_stalls([float(t) for t in args.stall_at.split(",")], args.stall_s)
    return main(rest)


if __name__ == "__main__":
    raise SystemExit(run(sys.argv[1:]))
