"""The flight's kernels compiled ahead of time (companion.app.aot, companion.core.jit): the
module builds, a process that loads it flies the same commands bit for bit as numba's kernels
without importing numba, and a missing, stale or incomplete module is refused or made up for
with a message that says why."""
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from companion.app import aot
from companion.base.net import free_udp_port
from sim_bridge.process import SimProcess
from tests.harness.processes import CompanionProcess, companion_args, read_events

BUILD_TIMEOUT = 1200  # the JIT warm-up and the AOT compile of every kernel, on a busy 2-core machine

# a pure-core flight (no plant: the plant's own kernels are numba's): the pipeline of a live step
# on a hovering vehicle with seeded noise, then a realistic-plant flight in-process
FLY = textwrap.dedent("""
    import json, math, sys
    from pathlib import Path
    import numpy as np
    mode, aot_dir, dump = sys.argv[1], sys.argv[2], sys.argv[3]
    if mode == "aot":
        from companion.app import aot
        aot.load(Path(aot_dir))
    from companion.assemble import detector_for, estimator_for
    from companion.base.config import load
    from companion.core import jit
    from companion.core.model import Model
    from companion.core.nmpc import NMPC
    from companion.core.pipeline import FTCPipeline
    from companion.core.trajectories import make_trajectory
    scn = load("scenario", "app_hover")
    model = Model.from_config(load("vehicle", scn.vehicle))
    est, cfg = estimator_for("aekf", model, plant="realistic")
    pipe = FTCPipeline(model, NMPC(model, load("controller", scn.controller)), make_trajectory(scn.reference),
                       est, detector_for("esn"), r_nominal=np.array(cfg.r_diag))
    x0 = np.zeros(12); x0[10] = 1.0
    pipe.reset(x0, t=0.0)
    rng = np.random.default_rng(3)
    us = []
    for k in range(1, 300):
        y = x0[[0, 1, 2, 3, 4, 5, 6, 8, 10]] + 1e-3 * rng.standard_normal(9)
        pipe.observe(k * model.dt, y, vz=0.0)
        us.append(pipe.command(k * model.dt, budget_ms=math.inf).u)
    core_only = {"numba": [m for m in sys.modules if m.split(".")[0] in ("numba", "llvmlite")][:3],
                 "mode": jit.mode(), "fallbacks": jit.jit_fallbacks()}
    from companion.experiments.flight import fly
    r = fly(load("scenario", "hover_realistic"), estimator="aekf", anomaly="esn", seed=4, plant="realistic")
    np.savez(dump, core=np.array(us), **{k: r.arrays[k] for k in ("x", "u", "theta_hat", "x_hat")})
    print(json.dumps(core_only | {"fallbacks_after": jit.jit_fallbacks()}))
""")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """``companion warmup`` into a cache directory of the tests' own (a copy of the suite's numba
    cache, so it loads rather than compiles): the tests put no AOT module into the suite's own
    directory, so which kernels the other live tests fly does not depend on the order they run in
    (numba's, unless someone ran ``companion warmup`` for these sources on this machine: the same
    commands either way, as the test below holds)."""
    from companion.base import kernel_cache

    cache = tmp_path_factory.mktemp("aot") / "cache"
    shutil.copytree(os.environ["NUMBA_CACHE_DIR"], cache, ignore=shutil.ignore_patterns("aot-*"))
    r = subprocess.run([sys.executable, "-m", "companion", "warmup"], capture_output=True, text=True,
                       timeout=BUILD_TIMEOUT, env={**os.environ, "NUMBA_CACHE_DIR": str(cache)})
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout)["aot"]
    if "error" in res and "C compiler" in res["error"]:
        pytest.skip(f"no C toolchain for numba's AOT compiler here: {res['error']}")
    assert "error" not in res, res
    d = cache / f"aot-{kernel_cache.current_hash()}"
    assert res["dir"] == str(d), res
    return d, res


def _fly(mode, d, tmp_path):
    dump = tmp_path / f"{mode}.npz"
    r = subprocess.run([sys.executable, "-c", FLY, mode, str(d), str(dump)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1]), np.load(dump)


def test_the_module_holds_every_flight_kernel(built):
    d, res = built
    m = json.loads((d / aot.MANIFEST).read_text())
    # every kernel a flight calls from Python (those only called by other kernels are compiled into
    # their callers; with a warm numba cache they have no signature of their own and are not exported)
    assert res["exported"] == len(m["exported"]) >= 10, res
    assert set(m["callbacks"]) == {"companion.core.nmpc.callbacks.objective", "companion.core.nmpc.callbacks.constraints"}
    for must in ("companion.core.estimation._filter_step", "companion.core.estimation._predict",
                 "companion.core.estimation._update", "companion.core.anomaly.kernels.esn_screen",
                 "companion.core.anomaly.kernels.esn_advance_step",
                 "companion.core.anomaly.kernels.ma_detect_step", "companion.core.model.euler_step",
                 "companion.core.nmpc.kernels.stage", "companion.core.nmpc.kernels.finish_block",
                 "companion.core.isolation._pair_kernel"):
        assert must in m["exported"], f"{must} not exported: {m['not_exported']}"


def test_aot_kernels_fly_the_same_commands_without_numba(built, tmp_path):
    d, _ = built
    info_aot, a = _fly("aot", d, tmp_path)
    info_jit, b = _fly("jit", d, tmp_path)
    assert info_aot["mode"] == "aot" and info_jit["mode"] == "jit"
    assert info_aot["numba"] == [], f"the AOT process imported {info_aot['numba']}"
    assert info_aot["fallbacks"] == [] and info_aot["fallbacks_after"] == [], info_aot
    for k in a.files:
        assert np.array_equal(a[k], b[k], equal_nan=True), \
            f"{k}: AOT and JIT differ, max {np.nanmax(np.abs(a[k] - b[k]))}"


def test_a_stale_or_missing_module_is_refused_with_the_reason(built, tmp_path):
    d, _ = built
    with pytest.raises(aot.AotError, match="run `companion warmup`"):
        aot.load(tmp_path / "nothing")
    stale = tmp_path / "stale"
    stale.mkdir()
    m = json.loads((d / aot.MANIFEST).read_text())
    (stale / aot.MANIFEST).write_text(json.dumps(m | {"source_hash": "0123456789abcdef"}))
    with pytest.raises(aot.AotError, match="other sources"):
        aot.load(stale)
    (stale / aot.MANIFEST).write_text("{not json")
    with pytest.raises(aot.AotError, match="unreadable manifest"):
        aot.load(stale)


def test_a_kernel_missing_from_the_module_is_compiled_by_numba():
    code = ("import types, numpy as np; from companion.core import jit; jit.use_aot(types.ModuleType('empty'), {}); "
            "from companion.core.model import trig; o = np.zeros(6); trig(np.full(12, 0.1), o); print(o); print(jit.jit_fallbacks())")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "companion.core.model.trig" in r.stdout.splitlines()[-1]


def test_use_aot_after_the_kernels_were_made_is_refused():
    import types

    import companion.core.model  # noqa: F401 - its kernels are made at import
    from companion.core import jit

    with pytest.raises(RuntimeError, match="before importing companion.core"):
        jit.use_aot(types.ModuleType("late"), {})
    assert jit.mode() == "jit"


def test_a_module_loaded_after_the_core_is_refused_not_half_used(built):
    d, _ = built
    code = ("from pathlib import Path; import companion.core.model; from companion.app import aot; "
            f"print(aot.select('auto')); aot.load(Path({str(d)!r}))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "AotError" in r.stderr and "imported first" in r.stderr, r.stderr[-2000:]
    assert "'kernels': 'jit'" in r.stdout, r.stdout


def test_run_with_aot_kernels_asked_for_and_none_built_exits_2(tmp_path):
    env_cache = tmp_path / "cache"
    r = subprocess.run([sys.executable, "-m", "companion", "run", "--kernels", "aot", "--connect", "udpin:127.0.0.1:9",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120,
                       env={**__import__("os").environ, "NUMBA_CACHE_DIR": str(env_cache)})
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "--kernels aot" in r.stderr and "companion warmup" in r.stderr, r.stderr[-2000:]


def test_a_live_flight_on_aot_kernels(built, tmp_path):
    """``companion run`` finds the module in numba's cache directory (the one ``companion warmup``
    wrote it to) and flies a lockstep hover on it over UDP, numba never imported."""
    d, _ = built
    env = {"NUMBA_CACHE_DIR": str(d.parent)}
    port = free_udp_port()
    out = tmp_path / "live"
    with SimProcess(f"udpout:127.0.0.1:{port}", "app_hover.yaml", log_path=tmp_path / "sim.log"):
        with CompanionProcess(companion_args(f"udpin:127.0.0.1:{port}", "app_hover", out, "--clock", "lockstep",
                                             "--duration", "4", "--kernels", "aot"),
                              log_path=tmp_path / "c.log", env=env) as c:
            rc = c.wait(300)
    s = json.loads((out / "summary.json").read_text())
    assert rc == 0 and s["end"] == "COMPLETED", s
    assert s["startup"]["kernels"] == "aot" and s["startup"]["numba_loaded"] is False, s["startup"]
    assert s["kernels"] == {"mode": "aot", "jit_fallbacks": [], "numba_loaded": False}, s["kernels"]
    connecting = next(e for e in read_events(out) if e["event"] == "connecting")
    assert connecting["kernels"]["kernels"] == "aot" and connecting["kernels"]["dir"] == str(d), connecting
