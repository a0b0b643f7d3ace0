"""``companion demo``: the main demonstration (see README)."""
from __future__ import annotations

import argparse
from pathlib import Path


def register(sub) -> None:
    d = sub.add_parser("demo", help="fly the paper's lemniscate and print a summary")
    d.add_argument("--out", default="out/demo")
    d.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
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
