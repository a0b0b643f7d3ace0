"""What the companion tells the ground in flight: the fault estimates as NAMED_VALUE_FLOAT
(``theta1..n`` at ``report.fault_hz``) and, each once when it appears, a motor fault estimate
above ``report.fault_threshold``, the controller's alerts, an isolated motor, a lost rotor and
sensor anomalies (at most every ``report.anomaly_statustext_s``) as events with a STATUSTEXT."""
from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.core.model import MEAS_NAMES
from companion.core.pipeline import FTCPipeline


class Reporter:
    """``event(kind, text, severity=..., **fields)`` writes the event and sends its STATUSTEXT;
    :meth:`step` runs once per control step with the pipeline's output."""

    def __init__(self, link, event, cfg, n_motors: int):
        self.link, self.event, self.cfg, self.n = link, event, cfg, n_motors
        self.fault_reported = np.zeros(n_motors, bool)
        self.alerts_active: set[str] = set()
        self.isolations_reported = 0
        self.losses_reported = 0
        self.last_anomaly_ms = -math.inf
        self.last_report_ms = -math.inf

    def step(self, ap_ms: float, out, y: np.ndarray, pipe: FTCPipeline, t: float | None = None) -> None:
        """``t``: the flight time of the step (None: not known, every fault estimate reported)."""
        rep = self.cfg.report
        th = out.theta_hat
        if ap_ms - self.last_report_ms >= 1000.0 / rep.fault_hz:
            self.last_report_ms = ap_ms
            for i, v in enumerate(th):
                self.link.named_value_float(ap_ms, f"theta{i + 1}", float(v))
        # In the start-up's identification the estimates are still being found: its burst moves
        # them by tenths (measured in live lockstep flights on the realistic plant, seeds 0-5: every
        # flight reported 2-6 healthy motors 1.0-1.3 s after the takeoff, estimates up to 0.29). A fault
        # estimate is reported from the start-up's end (the NAMED_VALUE_FLOATs carry it before).
        hi = th > rep.fault_threshold
        alerts = set(out.alerts)
        if t is not None and pipe.excite.identifying(t):
            hi[:] = False
            alerts.discard("theta_out_of_range")  # (the burst's, as above; every other alert is reported)
        for i in np.flatnonzero(hi & ~self.fault_reported):
            self.event("motor_fault", f"motor {i + 1} fault estimate {th[i]:.2f}",
                       severity=mavlink.MAV_SEVERITY_WARNING, motor=int(i + 1), theta=float(th[i]))
        self.fault_reported = (self.fault_reported & (th > 0.8 * rep.fault_threshold)) | hi
        # the controller's alerts, each reported when it appears (and again after it cleared)
        for a in alerts - self.alerts_active:
            self.event("controller_alert", FTCPipeline.ALERTS[a], severity=mavlink.MAV_SEVERITY_CRITICAL
                       if a != "theta_out_of_range" else mavlink.MAV_SEVERITY_WARNING, alert=a)
        self.alerts_active = alerts
        if len(pipe.isolations) < self.isolations_reported:  # the pipeline was reset
            self.isolations_reported = 0
        if len(pipe.rotor_losses) < self.losses_reported:
            self.losses_reported = 0
        for t_iso, iso in pipe.isolations[self.isolations_reported:]:
            self.event("motor_isolated", f"motor {iso.motor + 1} loss isolated: {iso.theta_after:.2f}",
                       severity=mavlink.MAV_SEVERITY_WARNING, motor=iso.motor + 1, theta=iso.theta_after,
                       t_fault=t_iso)
        self.isolations_reported = len(pipe.isolations)
        for t_loss, m in pipe.rotor_losses[self.losses_reported:]:
            left = self.n - int(pipe.lost.sum())
            self.event("rotor_lost", f"rotor {m + 1} lost: flying on {left} rotors, yaw given up, holding; "
                       f"landing in {self.cfg.failsafe.rotor_loss_land_after_s:.0f} s",
                       severity=mavlink.MAV_SEVERITY_CRITICAL, motor=m + 1, t_detect=t_loss, mode="rotor_loss")
        self.losses_reported = len(pipe.rotor_losses)
        flags = out.flags & np.isfinite(y)  # a missing row is not an anomaly
        if flags.any() and ap_ms - self.last_anomaly_ms >= rep.anomaly_statustext_s * 1000.0:
            self.last_anomaly_ms = ap_ms
            names = ",".join(MEAS_NAMES[i] for i in np.flatnonzero(flags))
            self.event("anomaly", f"sensor anomaly on {names}", severity=mavlink.MAV_SEVERITY_NOTICE)


__all__ = ["Reporter"]
