"""The live flight sequence's pure transitions (companion.app.sequence), without sockets: every
transition of advance(), the ready verdict, autoland() and the touchdown rule."""
import pytest

from companion.app.logs import PHASE_CODES
from companion.app.sequence import (ACCEPTED, AUTOLAND_WAIT_S, NO_ACK, OFFBOARD_SIGNAL_WAIT_S, Act, End, Inputs,
                                    Phase, advance, autoland, ready_verdict, touched_down)

DENIED = 2
READY = dict(offboard=False, armed=False, ready=True)


def test_phase_names_are_the_logged_ones():
    assert [p.value for p in Phase] == ["connect", "prestream", "offboard_wait", "arm_wait", "flying", "hold",
                                        "disarm_wait", "autoland", "takeover", "link_lost"]
    assert f"{Phase.HOLD}" == "hold" and Phase.HOLD == "hold"
    assert PHASE_CODES["hold"] == 6  # the signal log's code of the HOLD phase


def test_end_codes():
    assert {e.name: e.code for e in End} == {
        "COMPLETED": 0, "NO_HEARTBEAT": 10, "STREAMS_MISSING": 11, "OFFBOARD_REFUSED": 12, "ARM_REFUSED": 13,
        "NOT_READY": 14, "SETPOINT_IGNORED": 15, "PILOT_TAKEOVER": 20, "FAILSAFE_STALE": 21,
        "FAILSAFE_ESTIMATOR": 22, "LINK_LOST": 23, "INTERRUPTED": 24, "DISARMED": 25, "ERROR": 30}


# ---- PRESTREAM
def test_prestream_waits_for_the_idle_stream_then_commands_offboard():
    st = advance(Phase.PRESTREAM, Inputs(**READY, prestream_done=False))
    assert (st.phase, st.act, st.end) == (Phase.PRESTREAM, Act.NONE, None)
    st = advance(Phase.PRESTREAM, Inputs(**READY, prestream_done=True))
    assert (st.phase, st.act, st.end) == (Phase.OFFBOARD_WAIT, Act.COMMAND_OFFBOARD, None)


def test_prestream_waits_for_ready_within_the_timeout():
    st = advance(Phase.PRESTREAM, Inputs(ready=False, prestream_done=True, waited_ready_s=5.0, connected_s=5.0))
    assert (st.phase, st.act, st.end) == (Phase.PRESTREAM, Act.NONE, None)


def test_prestream_not_ready_after_the_timeout():
    st = advance(Phase.PRESTREAM, Inputs(ready=False, connected_s=61.0, ready_timeout_s=60.0))
    assert st.end is End.NOT_READY and st.act is Act.NONE


def test_prestream_in_offboard_and_unready_means_the_setpoint_is_ignored():
    i = Inputs(ready=False, offboard=True, waited_ready_s=OFFBOARD_SIGNAL_WAIT_S + 1.01, connected_s=4.0)
    st = advance(Phase.PRESTREAM, i)
    assert (st.end, st.act, st.why) == (End.SETPOINT_IGNORED, Act.HAND_BACK, "offboard_unready")
    # not yet that long
    assert ready_verdict(Inputs(ready=False, offboard=True, waited_ready_s=OFFBOARD_SIGNAL_WAIT_S)) is None
    assert ready_verdict(Inputs(ready=True, offboard=True, waited_ready_s=100.0, connected_s=100.0)) is None


# ---- OFFBOARD_WAIT
def test_offboard_accepted_and_ready_arms():
    st = advance(Phase.OFFBOARD_WAIT, Inputs(ack=ACCEPTED, offboard=True, ready=True))
    assert (st.phase, st.act) == (Phase.ARM_WAIT, Act.COMMAND_ARM)


def test_offboard_pending_waits():
    for i in (Inputs(ack=None, offboard=True, ready=True), Inputs(ack=ACCEPTED, offboard=False, ready=True)):
        st = advance(Phase.OFFBOARD_WAIT, i)
        assert (st.phase, st.act, st.end) == (Phase.OFFBOARD_WAIT, Act.NONE, None)


def test_offboard_accepted_but_unready_starts_the_timer_then_ends():
    st = advance(Phase.OFFBOARD_WAIT, Inputs(ack=ACCEPTED, offboard=True, ready=False, unready_s=None))
    assert (st.phase, st.act, st.end) == (Phase.OFFBOARD_WAIT, Act.MARK_UNREADY, None)
    st = advance(Phase.OFFBOARD_WAIT, Inputs(ack=ACCEPTED, offboard=True, ready=False, unready_s=1.0))
    assert (st.act, st.end) == (Act.NONE, None)
    st = advance(Phase.OFFBOARD_WAIT, Inputs(ack=ACCEPTED, offboard=True, ready=False,
                                             unready_s=OFFBOARD_SIGNAL_WAIT_S + 0.1))
    assert (st.act, st.end, st.why) == (Act.HAND_BACK, End.SETPOINT_IGNORED, "offboard_unready")


@pytest.mark.parametrize("ack", [DENIED, NO_ACK])
def test_offboard_refused(ack):
    st = advance(Phase.OFFBOARD_WAIT, Inputs(ack=ack, offboard=False, ready=True))
    assert st.end is End.OFFBOARD_REFUSED and st.why == "refused"


# ---- ARM_WAIT
def test_armed_starts_the_flight_once_a_state_is_known():
    i = dict(ack=ACCEPTED, offboard=True, armed=True, ready=True)
    assert advance(Phase.ARM_WAIT, Inputs(**i, state_known=False)).phase is Phase.ARM_WAIT
    st = advance(Phase.ARM_WAIT, Inputs(**i, state_known=True))
    assert (st.phase, st.act) == (Phase.FLYING, Act.START_FLIGHT)


def test_arm_pending_waits_in_offboard():
    st = advance(Phase.ARM_WAIT, Inputs(ack=None, offboard=True, ready=True))
    assert (st.phase, st.act, st.end) == (Phase.ARM_WAIT, Act.NONE, None)


def test_arm_refused():
    st = advance(Phase.ARM_WAIT, Inputs(ack=DENIED, offboard=True, ready=True))
    assert st.end is End.ARM_REFUSED and st.act is Act.NONE


def test_arm_refused_in_offboard_while_unready_is_the_setpoint_type():
    st = advance(Phase.ARM_WAIT, Inputs(ack=NO_ACK, offboard=True, ready=False))
    assert (st.end, st.act, st.why) == (End.SETPOINT_IGNORED, Act.HAND_BACK, "arm_refused_unready")


def test_leaving_offboard_while_arming_is_a_takeover():
    for ack in (None, ACCEPTED):
        st = advance(Phase.ARM_WAIT, Inputs(ack=ack, offboard=False, armed=False, ready=True))
        assert (st.phase, st.act, st.end) == (Phase.TAKEOVER, Act.TAKEOVER, None)


# ---- DISARM_WAIT
def test_disarm_wait():
    assert advance(Phase.DISARM_WAIT, Inputs(armed=False)).end is End.COMPLETED
    st = advance(Phase.DISARM_WAIT, Inputs(armed=True, ack=DENIED))
    assert (st.phase, st.act, st.end) == (Phase.DISARM_WAIT, Act.RETRY_DISARM, None)
    for ack in (None, ACCEPTED):  # accepted: the heartbeat's disarm follows
        st = advance(Phase.DISARM_WAIT, Inputs(armed=True, ack=ack))
        assert (st.phase, st.act, st.end) == (Phase.DISARM_WAIT, Act.NONE, None)


# ---- TAKEOVER
def test_takeover_ends_on_disarm_or_after_the_wait():
    st = advance(Phase.TAKEOVER, Inputs(armed=False))
    assert (st.end, st.why) == (End.PILOT_TAKEOVER, "disarmed")
    st = advance(Phase.TAKEOVER, Inputs(armed=True, takeover_s=31.0, takeover_wait_s=30.0))
    assert (st.end, st.why) == (End.PILOT_TAKEOVER, "timeout")
    st = advance(Phase.TAKEOVER, Inputs(armed=True, takeover_s=29.0, takeover_wait_s=30.0))
    assert (st.phase, st.end) == (Phase.TAKEOVER, None)


@pytest.mark.parametrize("phase", [Phase.CONNECT, Phase.FLYING, Phase.HOLD, Phase.AUTOLAND, Phase.LINK_LOST])
def test_the_flying_and_terminal_phases_are_not_advanced_here(phase):
    with pytest.raises(ValueError, match=phase.value):
        advance(phase, Inputs())


# ---- AUTOLAND
def test_autoland_holds_while_in_offboard_until_accepted():
    d = autoland(None, False, True, True, 0.1, End.FAILSAFE_STALE)
    assert d.send_hold and d.end is None and not d.acked
    d = autoland(None, False, False, True, 0.1, End.FAILSAFE_STALE)  # the autopilot switched already
    assert not d.send_hold and d.end is None


def test_autoland_accepted_waits_for_the_disarm():
    d = autoland(ACCEPTED, False, False, True, 0.1, End.FAILSAFE_ESTIMATOR)
    assert d.acked and d.end is None and d.why == "accepted"
    d = autoland(ACCEPTED, True, False, True, 10.0, End.FAILSAFE_ESTIMATOR)
    assert d.end is None and not d.acked
    d = autoland(ACCEPTED, True, False, False, 10.0, End.FAILSAFE_ESTIMATOR)
    assert (d.end, d.why) == (End.FAILSAFE_ESTIMATOR, "landed")
    d = autoland(ACCEPTED, True, False, True, AUTOLAND_WAIT_S + 1.0, End.FAILSAFE_ESTIMATOR)
    assert (d.end, d.why) == (End.FAILSAFE_ESTIMATOR, "timeout")


def test_autoland_for_a_signal_ends_when_accepted():
    d = autoland(ACCEPTED, False, True, True, 0.1, End.INTERRUPTED)
    assert d.acked and d.end is End.INTERRUPTED


@pytest.mark.parametrize("ack", [DENIED, NO_ACK])
def test_autoland_refused_ends(ack):
    d = autoland(ack, False, True, True, 0.1, End.FAILSAFE_STALE)
    assert (d.end, d.why, d.send_hold) == (End.FAILSAFE_STALE, "refused", False)


# ---- touchdown
def test_touched_down():
    hover = 10.0
    kw = dict(past_reference=False, mean_thrust_n=hover, hover_thrust_n=hover, autopilot_on_ground=False,
              landed_z_m=0.1)
    assert touched_down(0.05, 0.0, **kw)           # low and still
    assert not touched_down(0.05, -0.5, **kw)      # low but still descending
    assert not touched_down(0.5, 0.0, **kw)        # hovering above the ground
    # past the landing reference, still, thrust well under hover: resting whatever the height says
    assert touched_down(1.0, 0.0, **{**kw, "past_reference": True, "mean_thrust_n": 0.5 * hover})
    assert not touched_down(1.0, 0.0, **{**kw, "past_reference": True, "mean_thrust_n": 0.9 * hover})
    # the autopilot's land detector, if the height agrees
    assert touched_down(0.2, -0.5, **{**kw, "autopilot_on_ground": True})
    assert not touched_down(0.5, 0.0, **{**kw, "autopilot_on_ground": True})
