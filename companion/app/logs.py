"""Flight logs of the live companion, written as the flight goes.

- ``signals.csv``: one row per control step (autopilot time, flight time, phase, measurement,
  state and fault estimates, reference, motor commands, anomaly flags, solve and loop timing);
  flushed every ``flush_s`` of wall time, so a killed process leaves every row up to the last
  flush readable (a torn last line is skipped by :func:`read_log`).
- ``events.jsonl``: phase changes, commands, failsafes and STATUSTEXTs, one JSON object per line,
  flushed at once.
- ``link.tlog``: every MAVLink packet both ways (see :mod:`companion.app.link`).
- ``summary.json``: written at the end (how the flight ended, counters, timing statistics).

``companion plot LOG`` (``plot_log``) draws a flight from ``signals.csv``.
"""
from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path

import numpy as np

from companion.core.model import MEAS_NAMES, STATE_NAMES

PHASE_CODES = {"ground": 0, "takeoff": 1, "settle": 2, "mission": 3, "land": 4, "landed": 5,
               "hold": 6, "handed_back": 7, "rotor_loss": 8}


def columns(n_motors: int) -> list[str]:
    return (["t_boot_ms", "t_s", "phase"] + [f"y_{k}" for k in MEAS_NAMES] + [f"xh_{k}" for k in STATE_NAMES]
            + [f"theta_hat{i + 1}" for i in range(n_motors)] + [f"ref_{k}" for k in ("psi", "x", "y", "z")]
            + [f"u{i + 1}" for i in range(n_motors)] + ["flags", "status", "solve_ms", "compute_ms",
                                                        "latency_ms", "deadline_miss", "fallback"])


class SignalLog:
    """``write`` only queues the row's values (a control step pays for no formatting);
    :meth:`drain` formats and writes the queued rows, and flushes every ``flush_s``. The live loop
    drains while it waits for the next trigger (in real time there are at least half a period of
    idle after each step), so the file is at most one period behind the queue and one ``flush_s``
    behind on disk. Values are formatted as before (floats ``%.7g``)."""

    def __init__(self, path, n_motors: int, flush_s: float = 0.2):
        self.path = Path(path)
        self.f = open(self.path, "w", newline="")
        self.w = csv.writer(self.f)
        self.cols = columns(n_motors)
        self.w.writerow(self.cols)
        self.f.flush()
        self.flush_s = flush_s
        self._last = time.monotonic()
        self.rows = 0
        self._queue: list = []

    def write(self, values) -> None:
        self._queue.append(values)
        self.rows += 1

    @property
    def pending(self) -> int:
        return len(self._queue)

    def drain(self) -> None:
        """Format and write the queued rows; flush when ``flush_s`` has passed since the last flush."""
        q = self._queue
        if q and not self.f.closed:
            self._queue = []
            self.w.writerows([f"{v:.7g}" if isinstance(v, float) else v for v in row] for row in q)
        now = time.monotonic()
        if now - self._last >= self.flush_s:
            self.flush()
            self._last = now

    def flush(self) -> None:
        if not self.f.closed:
            if self._queue:
                q, self._queue = self._queue, []
                self.w.writerows([f"{v:.7g}" if isinstance(v, float) else v for v in row] for row in q)
            self.f.flush()

    def close(self) -> None:
        if not self.f.closed:
            self.flush()
            self.f.close()


class EventLog:
    def __init__(self, path):
        self.f = open(path, "a")

    def write(self, kind: str, **fields) -> dict:
        ev = {"wall": round(time.time(), 4), "event": kind, **fields}
        if not self.f.closed:
            self.f.write(json.dumps(ev, default=str) + "\n")
            self.f.flush()
        return ev

    def close(self) -> None:
        if not self.f.closed:
            self.f.close()


def read_log(path) -> dict[str, np.ndarray]:
    """The signal log as arrays keyed by column; a torn last line (killed writer) is skipped."""
    path = Path(path)
    if path.is_dir():
        path = path / "signals.csv"
    text = path.read_text()
    lines = text.splitlines()
    if not lines:
        raise ValueError(f"{path}: empty log")
    head = next(csv.reader([lines[0]]))
    rows = []
    for row in csv.reader(io.StringIO("\n".join(lines[1:]))):
        if len(row) != len(head):
            continue
        try:
            rows.append([float(v) for v in row])
        except ValueError:
            continue
    a = np.array(rows, float).reshape(-1, len(head))
    return {k: a[:, i] for i, k in enumerate(head)}


def read_events(path) -> list[dict]:
    path = Path(path)
    if path.is_dir():
        path = path / "events.jsonl"
    out = []
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def mission_rmse(a: dict) -> float:
    """Position RMSE (paper eq. 14) over the mission phase, measured position vs reference."""
    m = a["phase"] == PHASE_CODES["mission"]
    err = np.column_stack([a["y_x"] - a["ref_x"], a["y_y"] - a["ref_y"], a["y_z"] - a["ref_z"]])[m]
    err = err[np.all(np.isfinite(err), axis=1)]
    return float(np.sqrt(np.mean((err ** 2).sum(axis=1)))) if len(err) else float("nan")


def plot_log(path) -> list[Path]:
    """Draw a flight from its signal log; returns the figure paths (next to the log)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    a = read_log(path)
    out_dir = path if path.is_dir() else path.parent
    t = a["t_s"]
    n = sum(1 for k in a if k.startswith("theta_hat"))
    paths = []

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot(a["ref_x"], a["ref_y"], a["ref_z"], "k--", lw=1, label="reference")
    ax.plot(a["y_x"], a["y_y"], a["y_z"], "C0", lw=1.2, label="measured")
    ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.set_zlabel("z [m]")
    ax.legend()
    p = out_dir / "trajectory3d.png"
    fig.savefig(p, dpi=110), plt.close(fig)
    paths.append(p)

    fig, axs = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    for k, c in zip("xyz", ("C0", "C1", "C2")):
        axs[0].plot(t, a[f"y_{k}"] - a[f"ref_{k}"], c, lw=1, label=f"{k} error")
    axs[0].set_ylabel("position error [m]"), axs[0].legend(loc="upper right")
    for i in range(n):
        axs[1].plot(t, a[f"theta_hat{i + 1}"], lw=1, label=f"motor {i + 1}")
    axs[1].set_ylabel("fault estimate"), axs[1].legend(loc="upper right", ncol=3, fontsize=8)
    for i in range(n):
        axs[2].plot(t, a[f"u{i + 1}"], lw=0.8)
    axs[2].set_ylabel("motor thrust [N]")
    axs[3].plot(t, a["solve_ms"], lw=0.6, label="NMPC solve")
    axs[3].plot(t, a["compute_ms"], lw=0.6, label="step (in to out)")
    miss = a["deadline_miss"] > 0
    if miss.any():
        axs[3].plot(t[miss], a["compute_ms"][miss], "rx", label="deadline miss")
    axs[3].set_ylabel("[ms]"), axs[3].set_xlabel("flight time [s]"), axs[3].legend(loc="upper right")
    fig.tight_layout()
    p = out_dir / "flight.png"
    fig.savefig(p, dpi=110), plt.close(fig)
    paths.append(p)
    return paths


__all__ = ["SignalLog", "EventLog", "read_log", "read_events", "plot_log", "mission_rmse", "PHASE_CODES"]
