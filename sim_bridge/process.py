"""``sim-bridge`` as a child process, and stopping a child process whatever state it is in.

The live demo (``companion demo``) starts its simulator with :class:`SimProcess`; the tests and
benchmarks do too. Every wait is bounded; every child is killed on exit (``with`` blocks).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys

PY = sys.executable


def stop_process(p: subprocess.Popen, grace: float = 3.0) -> None:
    """Terminate a child (SIGCONT first: a stopped child cannot act on SIGTERM), then kill it."""
    if p.poll() is not None:
        return
    try:
        p.send_signal(signal.SIGCONT)  # a stopped child cannot act on SIGTERM
        p.terminate()
        p.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(timeout=grace)
    except ProcessLookupError:
        pass


class ChildProcess:
    """A child process in its own session, its output to ``log_path`` (or nowhere), stopped on leaving
    the ``with`` block whatever happened: ``with ChildProcess(args) as c: c.proc``; ``env``: variables
    set on top of this process's environment."""

    def __init__(self, args: list[str], log_path=None, env: dict[str, str] | None = None):
        self.args, self.log_path = list(args), log_path
        self.env = None if env is None else {**os.environ, **env}
        self.proc: subprocess.Popen | None = None

    def __enter__(self):
        out = open(self.log_path, "w") if self.log_path else subprocess.DEVNULL
        try:
            self.proc = subprocess.Popen(self.args, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                                         env=self.env)
        finally:
            if out is not subprocess.DEVNULL:
                out.close()  # the child holds its own copy
        return self

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout=timeout)

    def __exit__(self, *exc) -> None:
        if self.proc is not None:
            stop_process(self.proc)


class SimProcess(ChildProcess):
    """``sim-bridge`` as a child process: ``with SimProcess(link, ...) as sim: sim.proc``."""

    def __init__(self, link: str, scenario: str | None = None, clock: str = "lockstep", gcs_port: int | None = None,
                 ground_truth=None, log_path=None, extra=(), bind: int = 0):
        self.args = [PY, "-m", "sim_bridge", "--link", link, "--clock", clock]
        if link.startswith("udpout:"):
            self.args += ["--bind", str(bind)]
        if gcs_port is None:
            self.args += ["--no-gcs"]
        else:
            self.args += ["--gcs", f"udpout:127.0.0.1:{gcs_port}", "--gcs-bind", "0"]
        if scenario:
            self.args += ["--scenario", scenario]
        if ground_truth:
            self.args += ["--ground-truth", str(ground_truth)]
        self.args += list(extra)
        super().__init__(self.args, log_path)
