"""COMMAND_LONG with retries, and the MAV_RESULT of its COMMAND_ACK by name."""
from __future__ import annotations

import math
import time

from pymavlink.dialects.v20 import common as mavlink

from companion.app.sequence import NO_ACK
from companion.app.telemetry import AutopilotState

CMD_ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
CMD_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
CMD_SET_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL


def result_name(r) -> str:
    """MAV_RESULT as its name (NO_ACK: no COMMAND_ACK after the retries)."""
    if r is None or r < 0:
        return "no COMMAND_ACK"
    e = mavlink.enums["MAV_RESULT"].get(int(r))
    return e.name.removeprefix("MAV_RESULT_") if e is not None else f"result {r}"


class Command:
    """A COMMAND_LONG in flight: re-sent after ``timeout`` without ACK, ``retries`` times."""

    def __init__(self, link, target, ap: AutopilotState, cmd: int, params, timeout: float, retries: int):
        self.link, self.target, self.ap, self.cmd, self.params = link, target, ap, cmd, params
        self.timeout, self.retries = timeout, retries
        self.tries = 0
        self.sent_at = -math.inf
        self.result = None
        ap.acks.pop(cmd, None)
        self.poll()

    def poll(self):
        """None while waiting; the MAV_RESULT once acknowledged; NO_ACK when retries ran out."""
        if self.result is not None:
            return self.result
        ack = self.ap.acks.get(self.cmd)
        if ack is not None and ack[1] >= self.sent_at:
            self.result = ack[0]
            return self.result
        now = time.monotonic()
        if now - self.sent_at >= self.timeout:
            if self.tries > self.retries:
                self.result = NO_ACK
                return NO_ACK
            self.link.command_long(self.target, self.cmd, *self.params)
            self.tries += 1
            self.sent_at = now
        return None


__all__ = ["CMD_ARM", "CMD_SET_MODE", "CMD_SET_INTERVAL", "result_name", "Command"]
