"""The live companion's failsafe checks, pure: numbers in, a decision out (no sockets, no logs).

- :func:`link_lost`: nothing received for ``link_lost_s`` -> stop sending (the autopilot's
  offboard-loss failsafe takes over);
- :func:`stale` / :func:`hold_expired`: telemetry older than ``stale_s`` -> hold the last command
  ``hold_s`` (on the autopilot clock), then AUTO.LAND;
- :func:`offboard_lost`: the autopilot left OFFBOARD -> stop commanding at once and wait;
- :func:`estimate_fault`: a non-finite, unhealthy or implausible estimate -> fallback (hover trim
  corrected by the fault estimate), AUTO.LAND;
- :func:`on_signal`: SIGINT/SIGTERM -> AUTO.LAND (or AUTO.LOITER, ``on_signal: hold``) in flight,
  a disarm before it.

The shell (:mod:`companion.app.session`) words the events and sends the commands.
"""
from __future__ import annotations

import enum
import math

import numpy as np

from companion.app.settings import Failsafe
from companion.core.model import PHI, POS_IDX, THETA


def link_lost(now_s: float, last_rx_s: float | None, fs: Failsafe) -> bool:
    """Nothing received for longer than ``link_lost_s`` (monotonic seconds; None: nothing yet)."""
    return last_rx_s is not None and now_s - last_rx_s > fs.link_lost_s


def stale(att_age_ms: float, pos_age_ms: float, fs: Failsafe) -> bool:
    """The older of the attitude and position samples (autopilot clock) beyond ``stale_s``."""
    return max(att_age_ms, pos_age_ms) > fs.stale_s * 1000.0


def hold_expired(ap_ms: float, hold_since_ms: float, fs: Failsafe) -> bool:
    """The last command has been held ``hold_s`` since the telemetry went stale."""
    return ap_ms - hold_since_ms >= fs.hold_s * 1000.0


class InFlight(enum.Enum):
    """What the autopilot's mode and arming say of a flight the companion is commanding."""

    OK = "ok"
    LEFT_OFFBOARD = "left_offboard"  # a pilot (or the autopilot's own failsafe) took over
    DISARMED = "disarmed"


def offboard_lost(offboard: bool, armed: bool) -> InFlight:
    if not offboard:
        return InFlight.LEFT_OFFBOARD
    if not armed:
        return InFlight.DISARMED
    return InFlight.OK


def estimate_fault(x_hat: np.ndarray, theta_hat: np.ndarray, healthy: bool, pos_measured: np.ndarray | None,
                   fs: Failsafe) -> str | None:
    """Why the estimate cannot be flown on (None: it can): non-finite state or fault estimate, a
    diverged estimator (``healthy`` False), the position estimate further than
    ``max_position_error_m`` from the measured one, or a tilt beyond ``max_tilt_deg``."""
    if not (np.isfinite(x_hat).all() and np.isfinite(theta_hat).all()):
        return "non-finite state or fault estimate"
    if not healthy:
        return "estimator diverged (covariance)"
    if pos_measured is not None:
        d = x_hat[POS_IDX] - pos_measured
        err = math.sqrt(float(d.dot(d)))  # np.linalg.norm's own sum, without its wrapper (in every step)
        if err > fs.max_position_error_m:
            return f"estimate {err:.1f} m from the measured position"
    if max(abs(x_hat[PHI]), abs(x_hat[THETA])) > math.radians(fs.max_tilt_deg):
        return f"estimated tilt beyond {fs.max_tilt_deg:.0f} deg"
    return None


class OnSignal(enum.Enum):
    LAND = "land"      # in flight, on_signal land: AUTO.LAND
    HOLD = "hold"      # in flight, on_signal hold: AUTO.LOITER (hand back)
    DISARM = "disarm"  # armed before the flight: disarm, stop
    STOP = "stop"      # nothing to command: stop


def on_signal(in_flight: bool, armed: bool, handed_over: bool, fs: Failsafe) -> OnSignal:
    """SIGINT/SIGTERM: in flight land or hold as configured; armed before the flight (and not
    already handed over to the autopilot or a pilot) disarm; else just stop."""
    if in_flight:
        return OnSignal.LAND if fs.on_signal == "land" else OnSignal.HOLD
    if armed and not handed_over:
        return OnSignal.DISARM
    return OnSignal.STOP


__all__ = ["link_lost", "stale", "hold_expired", "InFlight", "offboard_lost", "estimate_fault", "OnSignal",
           "on_signal"]
