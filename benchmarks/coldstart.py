"""Cold-start benchmark: from a fresh wheel install to a companion ready to arm.

Builds the wheel, installs it into a fresh virtual environment outside the checkout (the
dependencies come from this environment through a path entry, as ``tests/test_wheel_install.py``
does), makes the installed package read-only (a system-wide install: numba then caches under the
user's cache directory) and points HOME / XDG_CACHE_HOME at empty directories (as root, whom a
read-only directory does not stop, NUMBA_CACHE_DIR names the empty cache instead), so nothing is
compiled yet. Then, against ``sim-bridge`` (started first and heard from, so its own compilation is
not counted) in lockstep, it measures:

- ``no_warmup``: the first ``companion run`` with an empty cache (it compiles during its warm-up,
  before connecting), then a second run (warm);
- ``with_warmup``: with a new empty cache, ``companion warmup`` (the install step: numba's cache,
  then the module compiled ahead of time, ``aot``), then the first ``companion run`` (it loads that
  module: ``kernels`` says which kernels flew), then a second one.

Each run's figures come from its ``summary.json: startup`` (seconds since the process started):
``init_s`` (imports and configs done), ``constructed_s`` (model, NMPC, estimator, detector built:
with a cold cache most of the compilation happens here), ``kernels_ready_s`` (and the warm-up of
every remaining kernel done; ``warmup_s`` is that last part), ``compile_or_load_s`` (=
``kernels_ready_s - init_s``: what the kernels cost this run), ``ready_to_arm_s`` (connected, streams checked, the idle
setpoint stream done and the autopilot ready: the moment OFFBOARD is commanded).

    python benchmarks/coldstart.py --json [--keep DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import stat
import subprocess
import sys
import sysconfig
import tempfile
import time
import venv
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def install(root: Path) -> tuple[Path, Path]:
    """(bin dir, package dir) of a fresh venv holding only this project's wheel (read-only)."""
    src = root / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "out", "*.egg-info",
                                                             "__pycache__", ".pytest_cache"))
    dist = root / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(dist), str(src)],
                   check=True, timeout=600)
    env_dir = root / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--quiet", "--no-deps",
                    str(next(dist.glob("ftc_companion-*.whl")))], check=True, timeout=600)
    pkg = site / "companion"
    for d in (site / "companion", site / "sim_bridge"):
        for p in [d, *d.rglob("*")]:
            p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    return env_dir / "bin", pkg


def fresh_env(root: Path, name: str) -> dict:
    home = root / name
    (home / "cache").mkdir(parents=True)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "NUMBA_CACHE_DIR")}
    env.update(HOME=str(home), XDG_CACHE_HOME=str(home / "cache"))
    if os.geteuid() == 0:  # root writes into a read-only package all the same: name the cache
        env["NUMBA_CACHE_DIR"] = str(home / "cache" / "numba")
    return env


def wait_heard(port: int, timeout: float) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))
        s.settimeout(timeout)
        try:
            s.recvfrom(4096)
            return True
        except OSError:
            return False


def fly(bindir: Path, env: dict, cwd: Path, out: Path, sim_env: dict) -> dict:
    """One ``companion run`` (1 s hover, lockstep) against a sim-bridge that is already up."""
    port = free_udp_port()
    sim = subprocess.Popen([str(bindir / "sim-bridge"), "--link", f"udpout:127.0.0.1:{port}", "--bind", "0",
                            "--clock", "lockstep", "--no-gcs", "--scenario", "app_hover.yaml"],
                           env=sim_env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           start_new_session=True)
    try:
        if not wait_heard(port, 300):
            raise RuntimeError("sim-bridge sent nothing within 300 s")
        t0 = time.monotonic()
        r = subprocess.run([str(bindir / "companion"), "run", "--connect", f"udpin:127.0.0.1:{port}",
                            "--scenario", "app_hover", "--clock", "lockstep", "--duration", "1", "--out", str(out)],
                           env=env, cwd=cwd, capture_output=True, text=True, timeout=600)
        wall = time.monotonic() - t0
    finally:
        sim.terminate()
        try:
            sim.wait(5)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait(5)
    s = json.loads((out / "summary.json").read_text())
    st = s.get("startup", {})
    if "init_s" in st and "kernels_ready_s" in st:
        st["compile_or_load_s"] = round(st["kernels_ready_s"] - st["init_s"], 3)
    return {"exit_code": r.returncode, "end": s["end"], "wall_s": round(wall, 2), **st}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--keep", default=None, help="work in this directory and keep it (default: a temporary one)")
    a = ap.parse_args(argv)
    root = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="coldstart-"))
    root.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.monotonic()
        bindir, pkg = install(root)
        res = {"install_s": round(time.monotonic() - t0, 1),
               "cache": "NUMBA_CACHE_DIR in a fresh home (running as root, which a read-only package does not stop)"
               if os.geteuid() == 0 else "numba's user-wide cache in a fresh home (the package is read-only)"}
        cwd = root / "run"
        cwd.mkdir()
        # the simulator keeps its kernels in a cache of its own, warmed by a first flight (whose
        # companion compiles into a cache used no further): only the companion starts cold below
        sim_env = dict(fresh_env(root, "home_sim"), NUMBA_CACHE_DIR=str(root / "sim_cache"))
        fly(bindir, fresh_env(root, "home_a"), cwd, root / "sim_only", sim_env)
        env_a = fresh_env(root, "home_b")
        res["no_warmup"] = {"first_run": fly(bindir, env_a, cwd, root / "a1", sim_env),
                            "second_run": fly(bindir, env_a, cwd, root / "a2", sim_env)}
        env_b = fresh_env(root, "home_c")
        t = time.monotonic()
        w = subprocess.run([str(bindir / "companion"), "warmup"], env=env_b, cwd=cwd, capture_output=True, text=True,
                           timeout=900)
        warm = json.loads(w.stdout) if w.returncode == 0 else {"error": w.stderr[-2000:]}
        res["with_warmup"] = {"warmup": {"exit_code": w.returncode, "wall_s": round(time.monotonic() - t, 2),
                                         "total_s": warm.get("total_s"), "cache_dirs": warm.get("cache_dirs"),
                                         "aot": warm.get("aot")},
                              "first_run": fly(bindir, env_b, cwd, root / "b1", sim_env),
                              "second_run": fly(bindir, env_b, cwd, root / "b2", sim_env)}
        res["load_average"] = os.getloadavg()
        first = res["with_warmup"]["first_run"]
        res["targets"] = {"first_run_ready_to_arm_le_10s": first.get("ready_to_arm_s", 99) <= 10.0,
                          "first_run_compile_le_5s": first.get("compile_or_load_s", 99) <= 5.0,
                          "warm_start_kernels_ready_le_2s": res["with_warmup"]["second_run"].get("kernels_ready_s", 99) <= 2.0}
    finally:
        if not a.keep:
            for p in root.rglob("*"):  # the package was made read-only
                try:
                    p.chmod(p.stat().st_mode | stat.S_IWUSR)
                except OSError:
                    pass
            shutil.rmtree(root, ignore_errors=True)
    print(json.dumps(res, indent=2) if a.json else res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
