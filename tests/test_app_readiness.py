"""The companion and an autopilot that is not ready yet, as PX4 SITL boots (against sim-bridge with
``SIM_BOOT_S``: system_status UNINIT, no ATTITUDE, arming refused): it waits for the streams and
for system_status STANDBY, then flies; when the streams do not come within ``ready_timeout_s``
it exits 11 naming the missing stream and what the autopilot reports."""
import yaml

from companion.base.net import free_udp_port
from sim_bridge.process import SimProcess
from tests.harness.processes import CompanionProcess, companion_args, has_event, read_events, wait_for
from companion.base.config import CONFIG_DIR

TIMEOUT = 120


def _fly(tmp_path, boot_s, *extra, config=None):
    """The companion first, the simulator once the companion is connecting (its kernels ready), so
    the simulated boot's ``boot_s`` is counted from then whatever the companion's start took (with
    its kernels to compile after a change of the code, one start took over a minute, and the boot
    was over before the companion asked for the streams). The companion's config (``config``, or
    the default) waits up to a minute for the simulator's first heartbeat."""
    port = free_udp_port()
    out = tmp_path / "comp"
    cfg = yaml.safe_load(((config or (CONFIG_DIR / "companion.yaml"))).read_text())
    cfg["heartbeat_timeout_s"] = 60.0
    path = tmp_path / "companion_readiness.yaml"
    path.write_text(yaml.safe_dump(cfg))
    args = companion_args(f"udpin:127.0.0.1:{port}", "app_hover", out, "--clock", "lockstep", "--duration", "1",
                          "--config", str(path), *extra)
    with CompanionProcess(args, log_path=tmp_path / "comp.log") as c:
        assert wait_for(lambda: has_event(out, "connecting") or c.proc.poll() is not None, 300), "companion not connecting"
        with SimProcess(f"udpout:127.0.0.1:{port}", "app_hover.yaml", log_path=tmp_path / "sim.log",
                        extra=["--param", f"SIM_BOOT_S={boot_s}"]):
            rc = c.wait(TIMEOUT)
    return rc, out, (tmp_path / "comp.log").read_text()


def test_waits_for_a_booting_autopilot_then_flies(tmp_path):
    # ATTITUDE withheld 12 s from the simulator's start (after the companion's: _fly): longer than
    # streams_timeout_s (5 s) after the companion's wait for the streams begins, with room for a
    # slow start of the simulator (with 7 s, in one fresh-clone run on a loaded machine, the streams
    # came 6 s after the heartbeat but within the 5 s of that wait, and no waiting_streams was said)
    rc, out, log = _fly(tmp_path, 12)
    ev = {e["event"]: e for e in read_events(out)}
    assert rc == 0, log[-2000:]
    assert "waiting_streams" in ev and "UNINIT" in ev["waiting_streams"]["text"]
    assert "streams_missing" not in ev
    assert ev["streams"]["wall"] - ev["heartbeat"]["wall"] > 5.0
    assert ev["takeoff"]["wall"] > ev["streams"]["wall"]


def test_still_booting_after_ready_timeout_exits_11_saying_why(tmp_path):
    cfg = yaml.safe_load((CONFIG_DIR / "companion.yaml").read_text())
    cfg["ready_timeout_s"] = 4.0
    path = tmp_path / "companion.yaml"
    path.write_text(yaml.safe_dump(cfg))
    rc, out, log = _fly(tmp_path, 60, config=path)
    kinds = [e["event"] for e in read_events(out)]
    ev = {e["event"]: e for e in read_events(out)}
    assert rc == 11 and "streams_missing" in ev, log[-2000:]
    assert "ATTITUDE" in ev["streams_missing"]["text"] and "UNINIT" in ev["streams_missing"]["text"]
    assert "takeoff" not in kinds and "offboard" not in kinds
