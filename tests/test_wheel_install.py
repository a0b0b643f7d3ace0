"""The project installs as a wheel and flies from anywhere: no source checkout needed.

A companion computer installs software with pip. This test builds the wheel, installs it into a
fresh virtual environment outside the checkout (its dependencies come from the test's own
environment through a path entry, not the project itself), and from a temporary directory flies a
short in-process flight and ``companion run`` against ``sim-bridge`` over UDP. Both read their
shipped configuration (vehicle, controller, estimator, detector, scenarios) from the installed
package.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

from companion.base.net import free_udp_port

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(bin dir, environment) of a fresh venv with only the built wheel of this project in it."""
    root = tmp_path_factory.mktemp("wheel")
    # build from a copy of the tracked tree: setuptools reuses a build/ folder it finds, and the
    # checkout's own build/ could hold files that no longer exist
    src = root / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "out", "*.egg-info",
                                                             "__pycache__", ".pytest_cache"))
    dist = root / "dist"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(dist), str(src)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"pip wheel failed:\n{r.stdout}\n{r.stderr}"
    wheels = list(dist.glob("ftc_companion-*.whl"))
    assert len(wheels) == 1, f"expected one wheel, got {wheels}"
    env_dir = root / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    # the dependencies (numpy, numba, nlopt, pymavlink, ...) from this environment; a path line in a
    # .pth file adds the folder but not the .pth files in it, so this checkout's editable install
    # is not seen
    Path(site, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--quiet", "--no-deps",
                        str(wheels[0])], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"installing the wheel failed:\n{r.stdout}\n{r.stderr}"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{env_dir / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    work = root / "work"
    work.mkdir()
    where = subprocess.run([str(py), "-c", "import companion, companion.base.config as c; print(companion.__file__); "
                            "print(c.CONFIG_DIR)"], capture_output=True, text=True, cwd=work, env=env)
    assert where.returncode == 0, where.stderr
    assert str(REPO) not in where.stdout, f"the installed package resolves into the checkout: {where.stdout}"
    return env_dir / "bin", env, work


def test_wheel_flies_in_process(installed):
    bindir, env, work = installed
    out = work / "flight"
    r = subprocess.run([str(bindir / "companion"), "experiment", "flight", "--scenario", "hover", "--out", str(out),
                        "--no-plots"], capture_output=True, text=True, cwd=work, env=env, timeout=900)
    assert r.returncode == 0, f"exit {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    s = json.loads((out / "summary.json").read_text())
    assert not s["crashed"] and s["final_error_m"] < 0.05, s


def test_wheel_companion_run_against_sim_bridge(installed):
    bindir, env, work = installed
    port = free_udp_port()
    out = work / "run"
    sim = subprocess.Popen([str(bindir / "sim-bridge"), "--link", f"udpout:127.0.0.1:{port}", "--bind", "0",
                            "--no-gcs", "--clock", "lockstep"], cwd=work, env=env, stdout=subprocess.DEVNULL,
                           stderr=subprocess.STDOUT, start_new_session=True)
    try:
        r = subprocess.run([str(bindir / "companion"), "run", "--connect", f"udpin:127.0.0.1:{port}", "--scenario",
                            "app_hover", "--duration", "2", "--clock", "lockstep", "--out", str(out)],
                           capture_output=True, text=True, cwd=work, env=env, timeout=900)
    finally:
        sim.terminate()
        try:
            sim.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait(timeout=10)
    events = (out / "events.jsonl").read_text() if (out / "events.jsonl").exists() else "(no events.jsonl)"
    assert r.returncode == 0, f"exit {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}\nevents:\n{events[-3000:]}"
    s = json.loads((out / "summary.json").read_text())
    assert s["end"] == "COMPLETED", s
