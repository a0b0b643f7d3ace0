"""Real PX4 SITL (v1.15.4, SIH) for the integration tests: find it, start one instance, stop it.

The firmware is looked for in ``../shared/px4/v1.15.4`` relative to the repository root; a test
that needs it skips, saying so, when it is not there. Each test module starts its own instance
(its own ``PX4_INSTANCE``, so its own ports, lock and socket) in a fresh working directory, stops
it by its process id (SIGTERM, which ``run.sh`` forwards to PX4) and removes the directory.

PX4 SITL calls its modules through ``px4-<module>`` aliases next to the ``px4`` binary (in the
build, symbolic links to it). In a copy of the firmware where those aliases became plain
files (a copy that did not keep the links), the startup script cannot set a single parameter
and PX4 starts without an airframe; the helper then runs the same binary and startup files from
a private directory whose aliases are links again (``PX4Sitl.prepared``).

Ports of instance N: PX4 listens for its onboard link on 14580 + N; from instance 10 on it sends
to 14549 until a partner speaks, then to the first partner for as long as it runs. So a client
listens on a port of its own and greets 127.0.0.1:14580 + N from it (``companion run --greet``),
and every later client of the same instance uses that same port.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PX4_ROOT = REPO.parent / "shared" / "px4"
FIRMWARE = PX4_ROOT / "v1.15.4"


def firmware_or_skip(fw: Path = FIRMWARE, bin_dir: str = "bin") -> Path:
    if not (fw / "run.sh").exists() or not (fw / bin_dir / "px4").exists():
        rel = fw.relative_to(PX4_ROOT.parent.parent) if fw.is_relative_to(PX4_ROOT.parent.parent) else fw
        pytest.skip(f"real PX4 SITL not found: needs ../{rel} (run.sh, {bin_dir}/px4) "
                    f"relative to the repository root ({fw} does not have them)")
    return fw


def _aliases_work(bin_dir: Path) -> bool:
    p = bin_dir / "px4-param"
    return p.exists() and os.access(p, os.X_OK)


def _runnable_copy(fw: Path, into: Path, bin_dir: str = "bin") -> Path:
    """``into`` with bin/ (the px4 binary and its aliases as links to it), etc -> the firmware's."""
    b = into / bin_dir
    b.mkdir(parents=True)
    shutil.copy2(fw / bin_dir / "px4", b / "px4")
    for f in (fw / bin_dir).iterdir():
        if f.name == "px4":
            continue
        if f.is_symlink() or (f.stat().st_size < 16 and f.read_bytes().strip() == b"px4"):
            (b / f.name).symlink_to("px4")
        else:
            shutil.copy2(f, b / f.name)
    (into / "etc").symlink_to(fw / "etc")
    shutil.copy2(fw / "run.sh", into / "run.sh")
    return into


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


class PX4Sitl:
    """One PX4 SITL instance: ``start()``, ``stop()``, ``console_tail()``.

    ``mode`` is run.sh's (``sih``: PX4's own physics; ``hexa`` / ``ext``: an external simulator,
    which must be listening on TCP 4560 + instance first, see sim-bridge --px4-sim); ``firmware``
    and ``bin_dir`` pick the build (v1.13.3 without lockstep: ``bin-nolockstep``, run.sh's
    PX4_FLAVOUR); ``params`` are set with px4-param once the startup script is through."""

    def __init__(self, instance: int, mode: str = "sih", firmware: Path = FIRMWARE, bin_dir: str = "bin",
                 env: dict | None = None):
        self.mode, self.firmware, self.bin_dir, self.extra_env = mode, firmware, bin_dir, dict(env or {})
        self.instance = instance
        self.sysid = instance + 1
        self.px4_port = 14580 + instance  # PX4's onboard link (local)
        self.client_port = 14540 + instance  # where our clients listen (greeting PX4 from it)
        self.tmp = Path(tempfile.mkdtemp(prefix=f"px4-test-{instance}-"))
        self.proc: subprocess.Popen | None = None
        self.prepared = False
        self.log_path = self.tmp / "console.log"

    @property
    def connect(self) -> str:
        return f"udpin:0.0.0.0:{self.client_port}"

    @property
    def greet(self) -> str:
        return f"127.0.0.1:{self.px4_port}"

    def start(self) -> "PX4Sitl":
        fw = firmware_or_skip(self.firmware, self.bin_dir)
        if not _port_free(self.px4_port) or not _port_free(self.client_port):
            pytest.skip(f"PX4 instance {self.instance}: UDP port {self.px4_port} or {self.client_port} is in use "
                        "(another PX4 or client on this machine)")
        root = fw
        if not _aliases_work(fw / self.bin_dir):
            root = _runnable_copy(fw, self.tmp / "fw", self.bin_dir)
            self.prepared = True
        self.root = root
        env = dict(os.environ, PX4_INSTANCE=str(self.instance), PX4_WORKDIR=str(self.tmp / "work"),
                   PX4_KEEP_WORKDIR="1", **self.extra_env)
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(["nice", "-n", "5", str(root / "run.sh"), self.mode], env=env, stdout=self._log,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=self.tmp,
                                     start_new_session=True)
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise AssertionError(f"PX4 exited at start (rc {self.proc.returncode}):\n{self.console_tail()}")
            if b"Startup script returned successfully" in self.log_path.read_bytes():
                return self
            if b"Startup script returned with return value" in self.log_path.read_bytes():
                self.stop()
                raise AssertionError(f"PX4's startup script failed:\n{self.console_tail()}")
            time.sleep(0.2)
        raise AssertionError(f"PX4 did not finish its startup script within 60 s:\n{self.console_tail()}")

    def console_tail(self, n: int = 40) -> str:
        try:
            lines = self.log_path.read_bytes().decode("utf-8", "replace").splitlines()
        except OSError:
            return "(no PX4 console log)"
        return "\n".join(lines[-n:])

    def module(self, *args: str, timeout: float = 10) -> str:
        """Run a PX4 module command on this instance (``px4-<module> --instance N ...``); its output."""
        root = self.tmp / "fw" if self.prepared else self.firmware
        r = subprocess.run([str(root / self.bin_dir / f"px4-{args[0]}"), "--instance", str(self.instance), *args[1:]],
                           capture_output=True, text=True, timeout=timeout, cwd=self.tmp)
        return r.stdout + r.stderr

    def param(self, name: str) -> str:
        return self.module("param", "show", name)

    def set_param(self, name: str, value) -> str:
        return self.module("param", "set", name, str(value))

    def descendants(self) -> list[int]:
        """The pids below the one we started (run.sh's PX4), from /proc."""
        out, todo = [], [self.proc.pid] if self.proc is not None else []
        while todo:
            pid = todo.pop()
            try:
                kids = [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
            except (OSError, ValueError):
                kids = []
            out += kids
            todo += kids
        return out

    @contextlib.contextmanager
    def throttled(self, stop_ms: float, period_ms: float):
        """PX4 stopped (SIGSTOP, by its pids) for ``stop_ms`` of every ``period_ms``: a host too
        busy to give it the CPU. Its clock, in lockstep with SIH, then runs at about
        1 - stop_ms / period_ms of the wall. Continued (SIGCONT) on the way out."""
        pids = self.descendants()
        assert pids, "no PX4 process below run.sh to throttle"
        done = threading.Event()

        def signal_all(sig):
            for pid in pids:
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass

        def run():
            while not done.is_set():
                signal_all(signal.SIGSTOP)
                done.wait(stop_ms / 1000.0)
                signal_all(signal.SIGCONT)
                done.wait((period_ms - stop_ms) / 1000.0)

        th = threading.Thread(target=run, name="px4-throttle", daemon=True)
        th.start()
        try:
            yield
        finally:
            done.set()
            th.join(5.0)
            signal_all(signal.SIGCONT)

    def stop(self) -> None:
        """SIGTERM to the pid we started (run.sh forwards it to PX4), then SIGKILL to it and to its
        children by pid if it does not end; the working directory is removed."""
        p = self.proc
        if p is not None and p.poll() is None:
            children = self.descendants()
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                for pid in [p.pid, *children]:
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                p.wait(5)
        if getattr(self, "_log", None) is not None:
            self._log.close()
        shutil.rmtree(self.tmp, ignore_errors=True)


def px4_fixture(instance: int, **kw):
    """A module-scoped pytest fixture body: a started instance, stopped and removed afterwards."""
    sitl = PX4Sitl(instance, **kw)
    try:
        sitl.start()
    except BaseException:
        sitl.stop()
        raise
    return sitl
