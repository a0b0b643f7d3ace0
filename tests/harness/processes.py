"""Test harness: the live companion as a child process, its event log, a serial bench on ptys.

Every wait is bounded; every child is killed on exit (``with`` blocks), whatever happened.
"""
from __future__ import annotations

import csv
import os
import pty
import select
import threading
import time
import tty
from pathlib import Path

from sim_bridge.process import PY, ChildProcess


def companion_args(connect: str, scenario: str, out, *extra) -> list[str]:
    return [PY, "-m", "companion", "run", "--connect", connect, "--scenario", scenario, "--out", str(out), *extra]


class CompanionProcess(ChildProcess):
    """``companion run ...`` (see :func:`companion_args`) as a child process."""


def wait_for(pred, timeout: float, step: float = 0.05) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(step)
    return False


def read_events(out) -> list[dict]:
    from companion.app.logs import read_events as r

    return r(Path(out) / "events.jsonl")


def has_event(out, kind: str) -> bool:
    return any(e.get("event") == kind for e in read_events(out))


def ground_truth_modes(path) -> list[str]:
    with open(path) as f:
        return [row["mode"] for row in csv.DictReader(f)]


class PtyPair:
    """Two pseudo-terminals joined like a null-modem cable: what one side's program writes to
    ``a`` the other reads from ``b`` (a serial bench without hardware)."""

    def __init__(self):
        self.ma, sa = pty.openpty()
        self.mb, sb = pty.openpty()
        for fd in (sa, sb, self.ma, self.mb):
            tty.setraw(fd)
        self.a, self.b = os.ttyname(sa), os.ttyname(sb)
        self._slaves = (sa, sb)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._pump, daemon=True)

    def _pump(self) -> None:
        peer = {self.ma: self.mb, self.mb: self.ma}
        while not self._stop.is_set():
            r, _, _ = select.select(list(peer), [], [], 0.05)
            for fd in r:
                try:
                    data = memoryview(os.read(fd, 65536))
                    while data:  # a pty takes what its buffer has room for: the rest is written after
                        data = data[os.write(peer[fd], data):]
                except OSError:
                    pass

    def __enter__(self) -> "PtyPair":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self.thread.join(timeout=2)
        for fd in (self.ma, self.mb, *self._slaves):
            try:
                os.close(fd)
            except OSError:
                pass
