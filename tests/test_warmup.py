"""Start-up and loop-overhead pieces of the live companion (no timing assertions: figures are in
docs/performance.md).

- the warm-up leaves nothing for a flight to compile: after it, live steps add no signature to
  any numba dispatcher, and the flight's own objects are untouched;
- ``companion warmup`` runs and says where the cache is;
- ``companion run`` imports no experiment, plotting or cluster code;
- the flight plan's one-phase path gives the general path's numbers exactly;
- the signal log's queue reaches the file (drain, flush, close);
- ``--pin`` checks its input, and ``--busy-wait``'s rest under SCHED_FIFO.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from companion.base.config import load
from companion.app.logs import SignalLog, read_log
from companion.app.plan import FlightPlan
from companion.app.warmup import numba_dispatchers, process_age_s, warm_up

from companion.core.estimation import make_estimator
from companion.core.model import Model
from companion.core.nmpc import NMPC
from companion.core.pipeline import FTCPipeline
from companion.core.trajectories import make_trajectory


def _signatures() -> dict[str, int]:
    return {k: len(d.signatures) for k, d in numba_dispatchers().items()}


def test_warm_up_leaves_nothing_to_compile_in_flight():
    scn = load("scenario", "app_hover")
    model = Model.from_config(load("vehicle", scn.vehicle))
    ctrl = load("controller", scn.controller)
    warm_up(model, ctrl, "aekf", "esn")
    before = _signatures()
    assert sum(before.values()) > 0
    # a flight's own pipeline, as the runner builds it, stepping through observe/command
    from companion.assemble import detector_for

    cfg = load("estimator", kind="aekf")
    pipe = FTCPipeline(model, NMPC(model, ctrl), make_trajectory(scn.reference), make_estimator(model, cfg),
                       detector_for("esn"), r_nominal=np.array(cfg.r_diag))
    x0 = np.zeros(12)
    x0[10] = 1.0
    pipe.reset(x0, t=0.0)
    for k in range(1, 30):
        y = x0[[0, 1, 2, 3, 4, 5, 6, 8, 10]].copy()
        pipe.observe(k * model.dt, y)
        out = pipe.command(k * model.dt + 0.004, budget_ms=5.0)
        assert np.all(np.isfinite(out.u))
    assert _signatures() == before, "a live step compiled a kernel the warm-up had not"


def test_warm_up_readies_the_onset_isolators_kernels():
    """The isolator fits its first window seconds into a flight: its kernels are compiled by the
    warm-up, with the argument types a flight's windows pass (single rotors and pairs)."""
    from companion.assemble import estimator_config
    from companion.core.isolation import OnsetIsolator

    scn = load("scenario", "app_hover")
    model = Model.from_config(load("vehicle", scn.vehicle))
    warm_up(model, load("controller", scn.controller), "aekf", "esn")
    before = _signatures()
    assert all(before[f"companion.core.isolation.{k}"] >= 1
               for k in ("_unexplained_kernel", "_single_kernel", "_pair_kernel")), before
    iso = OnsetIsolator(model, estimator_config("aekf", model.dt, plant="realistic").isolation)
    assert iso.pairs
    iso.reset()
    rng = np.random.default_rng(3)
    x = np.zeros(12)
    for k in range(40):
        y = np.zeros(9)
        y[[1, 3]] = 0.01 * rng.standard_normal(2) + (0.05 * (k - 20) if k > 20 else 0.0)
        iso.step(y, x, model.hover_thrust() * (1.0 + 0.1 * rng.standard_normal(model.n_motors)), np.zeros(model.n_motors))
    assert _signatures() == before, "the isolator compiled a kernel the warm-up had not"


def test_warm_up_does_not_touch_the_flight_objects():
    scn = load("scenario", "app_hover")
    model = Model.from_config(load("vehicle", scn.vehicle))
    ctrl = load("controller", scn.controller)

    def fly(warm: bool) -> np.ndarray:
        cfg = load("estimator", kind="aekf")
        pipe = FTCPipeline(model, NMPC(model, ctrl), make_trajectory(scn.reference), make_estimator(model, cfg),
                           r_nominal=np.array(cfg.r_diag))
        if warm:
            warm_up(model, ctrl, "aekf", "none")
        x0 = np.zeros(12)
        x0[10] = 0.5
        pipe.reset(x0, t=0.0)
        us = []
        for k in range(1, 20):
            pipe.observe(k * model.dt, x0[[0, 1, 2, 3, 4, 5, 6, 8, 10]])
            us.append(pipe.command(k * model.dt, budget_ms=math.inf).u)
        return np.array(us)

    assert np.array_equal(fly(False), fly(True))


def test_warmup_command_reports_the_cache():
    # numba's cache only: the suite's live flights fly numba's kernels (tests/test_aot.py builds and
    # flies the ahead-of-time module in a cache directory of its own)
    r = subprocess.run([sys.executable, "-m", "companion", "warmup", "--no-aot"], capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert {(x["estimator"], x["anomaly"]) for x in out["runs"]} == {
        (e, d) for e in ("aekf", "ekf") for d in ("esn", "lpf", "none")}
    assert out["cache_dirs"], "numba reports where it caches"
    assert out["process_s"] > 0
    assert "aot" not in out


def test_run_imports_flight_code_only():
    code = ("import sys, companion.cli as c; c.build_parser(flight_only=True); import companion.app.session; "
            "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('matplotlib', 'dask', 'distributed', 'tqdm', 'pyulog', 'mavsdk', 'sim_bridge', 'casadi') "
            "or m.startswith('companion.experiments') or m.startswith('companion.sources'))))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "", f"companion run imports {r.stdout.strip()}"


def _general_sample(plan: FlightPlan, t) -> np.ndarray:
    """The plan's reference computed through every phase mask (the general path)."""
    t = np.atleast_1d(np.asarray(t, float))
    out = np.empty(t.shape + (4,))
    s = np.clip(t / plan.t_takeoff, 0.0, 1.0)
    b = 0.5 * (1.0 - np.cos(math.pi * s))
    start = np.concatenate([[plan.yaw0], plan.p0])
    out[:] = start + b[:, None] * (plan.start - start)
    out[t >= plan.t_takeoff] = plan.start
    m = (t >= plan.t_mission) & (t < plan.t_land)
    if m.any():
        out[m] = plan.mission.sample(t[m] - plan.t_mission)
    m = t >= plan.t_land
    if m.any():
        out[m] = plan.end
        out[m, 3] = np.maximum(plan.end[3] - plan.land_speed * (t[m] - plan.t_land), plan.z_final)
    return out


@pytest.mark.parametrize("scenario", ["lemniscate", "hover", "waypoints"])
def test_flight_plan_fast_path_is_the_general_path(scenario):
    plan = FlightPlan(make_trajectory(load("scenario", scenario).reference), 12.0, [0.3, -0.2, 0.05], 0.4)
    dt, n = 0.01, 100
    for t0 in np.arange(-0.5, plan.t_end + 2.0, 0.01):
        h = plan.horizon(t0, dt, n, True)
        assert np.array_equal(h, _general_sample(plan, t0 + dt * np.arange(1, n + 1)))
        h[:] = np.nan  # each horizon is the caller's own (one held point is copied, not shared)
        assert np.array_equal(plan.sample(t0), _general_sample(plan, t0)[0])
    assert np.array_equal(plan.horizon(3.0, dt, n, False), np.broadcast_to(plan.sample(3.0), (n, 4)))


def test_signal_log_queue_reaches_the_file(tmp_path):
    log = SignalLog(tmp_path / "signals.csv", 6, flush_s=0.0)
    row = [1, 0.5, 3] + [0.25] * (len(log.cols) - 3)
    log.write(row)
    assert log.pending == 1
    log.drain()
    assert log.pending == 0
    a = read_log(tmp_path / "signals.csv")
    assert a["t_boot_ms"].tolist() == [1.0] and a["u6"].tolist() == [0.25]
    log.write([2, 0.6, 3] + [math.nan] * (len(log.cols) - 3))
    log.close()  # a row still queued is written on close
    assert read_log(tmp_path / "signals.csv")["t_boot_ms"].tolist() == [1.0, 2.0]


@pytest.mark.parametrize("pin", ["x", "99", "-1", ","])
def test_pin_bad_input_is_a_clear_error(pin, tmp_path):
    r = subprocess.run([sys.executable, "-m", "companion", "run", "--pin", pin, "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "--pin" in r.stderr


def test_process_age():
    assert 0.0 < process_age_s() < 24 * 3600


def test_cpus_setting_is_validated():
    
    from companion.base.config import ConfigError

    assert load("companion", None, cpus=[0]).cpus == [0]
    with pytest.raises(ConfigError, match="cpus"):
        load("companion", None, cpus=[-1])


def test_busy_wait_rests_under_sched_fifo(tmp_path):
    """A SCHED_FIFO process that never sleeps is throttled by the kernel once it has run 95 % of a
    second: under SCHED_FIFO the busy loop sleeps a tenth of each period first (by default), and a
    shorter rest is refused, in the config and on the command line, saying why."""
    from companion.app.settings import busy_rest_s
    from companion.base.config import ConfigError

    cfg = load("companion", None, busy_wait=True, rt_priority=40)
    assert busy_rest_s(cfg, fifo=True) == pytest.approx(0.001)
    assert busy_rest_s(cfg, fifo=False) == 0.0  # SCHED_FIFO refused: no throttling to keep under
    assert busy_rest_s(load("companion", None, busy_wait=True, busy_wait_rest_ms=2.5), fifo=False) == 0.0025
    assert busy_rest_s(load("companion", None), fifo=True) == 0.0
    assert busy_rest_s(load("companion", None, busy_wait=True, rt_priority=40, rate_hz=50), fifo=True) == 0.002
    with pytest.raises(ConfigError, match="busy_wait_rest_ms 0.5 with rt_priority 40"):
        load("companion", None, busy_wait=True, rt_priority=40, busy_wait_rest_ms=0.5)
    with pytest.raises(ConfigError, match="busy_wait_rest_ms"):
        load("companion", None, busy_wait=True, busy_wait_rest_ms=-1)
    bad = tmp_path / "companion.yaml"
    bad.write_text("busy_wait: true\nrt_priority: 40\nbusy_wait_rest_ms: 0.5\n")
    r = subprocess.run([sys.executable, "-m", "companion", "run", "--config", str(bad), "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "busy_wait_rest_ms" in r.stderr and "throttling" in r.stderr and str(bad) in r.stderr, r.stderr
