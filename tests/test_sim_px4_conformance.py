"""sim-bridge answers the exchanges of benchmarks/px4_diff.py as real PX4 v1.15.4 SITL (SIH) did
when measured with that script (values below), for every behaviour fixed after it. No firmware
needed: the PX4 side is the recorded measurement (rerun the script against ../shared/px4 to
check it again). The differences that stay are listed, with the reason, in docs/sim_bridge.md."""
import importlib.util
from pathlib import Path

import pytest

spec = importlib.util.spec_from_file_location("px4_diff", Path(__file__).resolve().parents[1] / "benchmarks" / "px4_diff.py")
px4_diff = importlib.util.module_from_spec(spec)
spec.loader.exec_module(px4_diff)

# measured on PX4 v1.15.4 SITL SIH with benchmarks/px4_diff.py
PX4_V1154 = {
    "heartbeat.autopilot": 12,
    "heartbeat.mode at start": "AUTO.LOITER",
    "ODOMETRY.child_frame_id": 1,
    "SET_MESSAGE_INTERVAL ATTITUDE 25 Hz": "ACCEPTED",
    "SET_MESSAGE_INTERVAL unknown id 9999": "FAILED",
    "REQUEST_MESSAGE AUTOPILOT_VERSION": "ACCEPTED",
    "  AUTOPILOT_VERSION before its ACK": True,
    "  HOME_POSITION before its ACK": True,
    "REQUEST_MESSAGE unknown id 12345": "DENIED",
    "unknown command 31010": "UNSUPPORTED",
    "param COM_OBL_RC_ACT": "0 (type 6)",
    "param COM_DISARM_PRFLT": "10 (type 9)",
    "param NO_SUCH_PARAM": "no answer",
    "ARM_DISARM param1=2": "no ACK",
    "  armed after param1=2": False,
    "forced ARM (21196) in AUTO.LAND": "TEMPORARILY_REJECTED",
    "  armed after forced arm": False,
    "DO_SET_MODE OFFBOARD disarmed, no setpoints": "ACCEPTED",
    "  mode / system_status after": "OFFBOARD / 0",
    "ARM in OFFBOARD without setpoints": "TEMPORARILY_REJECTED",
    "ARM in OFFBOARD with a rates stream": "ACCEPTED",
    "  mode / system_status in the failsafe": "POSCTL / 5",
    "  disarmed after landing": True,
}
PX4_TIMES = {"  disarmed on the ground in OFFBOARD after_s": 11.0,  # COM_DISARM_PRFLT 10 s
             "offboard loss: left OFFBOARD after_s": 1.3}  # COM_OF_LOSS_T 1 s


@pytest.fixture(scope="module")
def sim():
    return px4_diff.run_sim()


@pytest.mark.parametrize("key", sorted(PX4_V1154))
def test_sim_bridge_answers_as_px4(sim, key):
    assert sim[key] == PX4_V1154[key], f"{key}: sim-bridge {sim[key]!r}, PX4 v1.15.4 {PX4_V1154[key]!r}"


@pytest.mark.parametrize("key", sorted(PX4_TIMES))
def test_sim_bridge_timers_as_px4(sim, key):
    assert isinstance(sim[key], float) and abs(sim[key] - PX4_TIMES[key]) <= 1.5, (key, sim[key])
