"""The live flight sequence as a pure state machine (no sockets, no clocks, no logs).

The shell (:mod:`companion.app.session`) feeds :func:`advance` what the autopilot reports this
step and how long the timers have run (:class:`Inputs`); it answers the next :class:`Phase` and
what to do (:class:`Act`), or how the run ends (:class:`End`), with the reason as a key the shell
turns into its event text. The flying phases (``FLYING``, ``HOLD``) are the control step's and
the failsafes' (:mod:`companion.app.failsafe`); ``AUTOLAND`` is decided by :func:`autoland`.

    CONNECT -> PRESTREAM -> OFFBOARD_WAIT -> ARM_WAIT -> FLYING <-> HOLD -> DISARM_WAIT -> end
    any flying phase -> AUTOLAND (failsafe, signal) | TAKEOVER (autopilot left OFFBOARD)
    any phase -> LINK_LOST (nothing received)
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
NO_ACK = -1  # the command's retries ran out without a COMMAND_ACK
#: OFFBOARD shown but system_status UNINIT this long: the autopilot ignores our setpoints
OFFBOARD_SIGNAL_WAIT_S = 2.5
#: after the autopilot accepted AUTO.LAND / AUTO.LOITER, wait at most this long for its disarm
AUTOLAND_WAIT_S = 120.0


class Phase(enum.StrEnum):
    """Where the companion is in the flight sequence (the names written in events.jsonl)."""

    CONNECT = "connect"              # heartbeat and streams (before the loop)
    PRESTREAM = "prestream"          # idle setpoints stream, waiting until the autopilot is ready
    OFFBOARD_WAIT = "offboard_wait"  # DO_SET_MODE OFFBOARD sent
    ARM_WAIT = "arm_wait"            # COMPONENT_ARM_DISARM arm sent
    FLYING = "flying"                # the NMPC commands
    HOLD = "hold"                    # telemetry stale: the last command held
    DISARM_WAIT = "disarm_wait"      # on the ground, motors idle, disarm sent
    AUTOLAND = "autoland"            # AUTO.LAND (or AUTO.LOITER) commanded, handing over
    TAKEOVER = "takeover"            # the autopilot left OFFBOARD: not commanding
    LINK_LOST = "link_lost"          # nothing received: not sending


FLIGHT_PHASES = (Phase.FLYING, Phase.HOLD)


class End(enum.Enum):
    """How a run ended: (exit code, sentence)."""

    COMPLETED = (0, "flight completed: landed and disarmed")
    NO_HEARTBEAT = (10, "no heartbeat from the autopilot")
    STREAMS_MISSING = (11, "the telemetry the estimator needs does not arrive")
    OFFBOARD_REFUSED = (12, "the autopilot refused OFFBOARD")
    ARM_REFUSED = (13, "the autopilot refused to arm")
    NOT_READY = (14, "the autopilot did not become ready to arm (its pre-flight checks did not pass)")
    SETPOINT_IGNORED = (15, "the autopilot does not take the chosen setpoint type: OFFBOARD cannot be entered or kept")
    PILOT_TAKEOVER = (20, "the autopilot left OFFBOARD (pilot took over): stopped commanding")
    FAILSAFE_STALE = (21, "telemetry stale: held the last command, then commanded AUTO.LAND")
    FAILSAFE_ESTIMATOR = (22, "estimator failed: fallback, then commanded AUTO.LAND")
    LINK_LOST = (23, "link lost: stopped sending, the autopilot's offboard-loss failsafe takes over")
    INTERRUPTED = (24, "interrupted by a signal: landing/hold commanded, logs flushed")
    DISARMED = (25, "the autopilot disarmed during the flight")
    ERROR = (30, "internal error: stopped sending")

    @property
    def code(self) -> int:
        return self.value[0]

    @property
    def text(self) -> str:
        return self.value[1]


class Act(enum.Enum):
    """What the shell does on a transition (besides the idle setpoint every pre-flight step sends)."""

    NONE = "none"
    COMMAND_OFFBOARD = "command_offboard"  # DO_SET_MODE OFFBOARD
    COMMAND_ARM = "command_arm"            # COMPONENT_ARM_DISARM 1
    START_FLIGHT = "start_flight"          # t = 0, the plan from the current state, the pipeline reset
    RETRY_DISARM = "retry_disarm"          # COMPONENT_ARM_DISARM 0 again
    MARK_UNREADY = "mark_unready"          # start the OFFBOARD-but-not-ready timer
    TAKEOVER = "takeover"                  # stop commanding, wait for the disarm
    HAND_BACK = "hand_back"                # leave OFFBOARD for AUTO.LOITER, then end


@dataclass(frozen=True, slots=True)
class Inputs:
    """One step's view of the autopilot and the timers [s]."""

    ack: int | None = None      # the pending command: None waiting, its MAV_RESULT, or NO_ACK
    offboard: bool = False
    armed: bool = False
    ready: bool = False         # HEARTBEAT system_status STANDBY or ACTIVE
    prestream_done: bool = False  # the idle stream has run its prestream_s (autopilot clock)
    state_known: bool = False   # a measured state to start the flight from
    waited_ready_s: float = 0.0  # since the wait for ready began (0 while ready)
    connected_s: float = 0.0    # since the connection
    ready_timeout_s: float = 60.0
    unready_s: float | None = None  # since OFFBOARD was accepted while not ready (None: not started)
    takeover_s: float = 0.0     # since the autopilot left OFFBOARD
    takeover_wait_s: float = 30.0


@dataclass(frozen=True, slots=True)
class Step:
    phase: Phase
    act: Act = Act.NONE
    end: End | None = None
    why: str = ""  # the reason, a key the shell words (e.g. "refused", "not_ready", "disarmed")


def ready_verdict(i: Inputs) -> Step | None:
    """During the idle stream, while the autopilot is not ready to arm: an end when it will not be
    (in OFFBOARD with our setpoints streaming and still unready: the setpoint type is ignored;
    not ready ``ready_timeout_s`` after connecting), else None (keep waiting)."""
    if i.ready:
        return None
    if i.offboard and i.waited_ready_s > OFFBOARD_SIGNAL_WAIT_S + 1.0:
        return Step(Phase.PRESTREAM, Act.HAND_BACK, End.SETPOINT_IGNORED, "offboard_unready")
    if i.connected_s > i.ready_timeout_s:
        return Step(Phase.PRESTREAM, end=End.NOT_READY, why="not_ready")
    return None


def advance(phase: Phase, i: Inputs) -> Step:
    """The next phase of the pre- and post-flight sequence (PRESTREAM, OFFBOARD_WAIT, ARM_WAIT,
    DISARM_WAIT, TAKEOVER) from one step's inputs."""
    if phase is Phase.PRESTREAM:
        verdict = ready_verdict(i)
        if verdict is not None:
            return verdict
        if i.prestream_done and i.ready:
            return Step(Phase.OFFBOARD_WAIT, Act.COMMAND_OFFBOARD, why="ready_to_arm")
        return Step(phase)
    if phase is Phase.OFFBOARD_WAIT:
        if i.ack == ACCEPTED and i.offboard and i.ready:
            return Step(Phase.ARM_WAIT, Act.COMMAND_ARM, why="offboard")
        if i.ack == ACCEPTED and i.offboard:
            # PX4 (>= 1.14) accepts OFFBOARD while disarmed and then reports its pre-flight checks
            # failing (system_status UNINIT) when no setpoint it acts on arrives
            if i.unready_s is None:
                return Step(phase, Act.MARK_UNREADY)
            if i.unready_s > OFFBOARD_SIGNAL_WAIT_S:
                return Step(phase, Act.HAND_BACK, End.SETPOINT_IGNORED, "offboard_unready")
            return Step(phase)
        if i.ack is not None and i.ack != ACCEPTED:
            return Step(phase, end=End.OFFBOARD_REFUSED, why="refused")
        return Step(phase)
    if phase is Phase.ARM_WAIT:
        if i.ack == ACCEPTED and i.armed:
            return Step(Phase.FLYING, Act.START_FLIGHT, why="takeoff") if i.state_known else Step(phase)
        if i.ack is not None and i.ack != ACCEPTED:
            if i.offboard and not i.ready:
                return Step(phase, Act.HAND_BACK, End.SETPOINT_IGNORED, "arm_refused_unready")
            return Step(phase, end=End.ARM_REFUSED, why="refused")
        if not i.offboard:
            return Step(Phase.TAKEOVER, Act.TAKEOVER, why="left_offboard")
        return Step(phase)
    if phase is Phase.DISARM_WAIT:
        if not i.armed:
            return Step(phase, end=End.COMPLETED, why="disarmed")
        if i.ack is not None and i.ack != ACCEPTED:
            return Step(phase, Act.RETRY_DISARM)
        return Step(phase)
    if phase is Phase.TAKEOVER:
        if not i.armed:
            return Step(phase, end=End.PILOT_TAKEOVER, why="disarmed")
        if i.takeover_s > i.takeover_wait_s:
            return Step(phase, end=End.PILOT_TAKEOVER, why="timeout")
        return Step(phase)
    raise ValueError(f"advance: phase {phase.value!r} is not a pre- or post-flight phase "
                     f"(the control step and the failsafes run FLYING and HOLD, autoland() AUTOLAND)")


@dataclass(frozen=True, slots=True)
class Autoland:
    """What the shell does in AUTOLAND: ``send_hold`` the held command, ``acked`` the mode change
    was just accepted, ``end`` the run ends (None: stay), ``why`` the reason key."""

    send_hold: bool = False
    acked: bool = False
    end: End | None = None
    why: str = ""


def autoland(ack: int | None, acked: bool, offboard: bool, armed: bool, waited_s: float, reason: End) -> Autoland:
    """AUTOLAND: until the autopilot accepts the mode change, keep the vehicle commanded (the held
    command while it is still in OFFBOARD); refused, end at once; accepted, end when it has landed
    and disarmed, or after ``AUTOLAND_WAIT_S``. A signal's landing ends as soon as it is accepted.
    ``reason`` is the End the landing was commanded for."""
    if not acked:
        if ack == ACCEPTED:
            return Autoland(acked=True, end=End.INTERRUPTED if reason is End.INTERRUPTED else None, why="accepted")
        if ack is not None:
            return Autoland(end=reason, why="refused")
        return Autoland(send_hold=offboard)
    if not armed:
        return Autoland(end=reason, why="landed")
    if waited_s > AUTOLAND_WAIT_S:
        return Autoland(end=reason, why="timeout")
    return Autoland()


def touched_down(height_m: float, vz_mps: float, past_reference: bool, mean_thrust_n: float, hover_thrust_n: float,
                 autopilot_on_ground: bool, landed_z_m: float) -> bool:
    """On the ground (while the plan is landing): below ``landed_z_m`` over the takeoff point and
    not moving vertically; or resting whatever the height says: past the landing reference's end
    (it is below the ground), not moving vertically while the command stays well under the hover
    thrust (PX4's EKF2 height can drift a metre over a SITL flight: the ground is then not where
    the takeoff was, and PX4's land detector waits for the thrust to drop); or the autopilot's
    land detector says so and the height agrees it is not in the air."""
    still = abs(vz_mps) < 0.3
    low = height_m < landed_z_m
    resting = past_reference and still and mean_thrust_n < 0.85 * hover_thrust_n
    return (low and still) or resting or (autopilot_on_ground and height_m < 0.3)


__all__ = ["Phase", "FLIGHT_PHASES", "End", "Act", "Inputs", "Step", "advance", "ready_verdict", "Autoland",
           "autoland", "touched_down", "ACCEPTED", "NO_ACK", "OFFBOARD_SIGNAL_WAIT_S", "AUTOLAND_WAIT_S"]
