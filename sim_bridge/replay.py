"""``sim-bridge --replay FILE.ulg``: a recorded PX4 flight in place of the simulated plant.

:class:`ReplayPlant` stands in for :class:`sim_bridge.physics.Plant` inside the
:class:`~sim_bridge.simulator.Simulator`: it has the plant's ``state``, ``t``, ``theta``,
``u_act``, ``faults``, ``step(u, dt)`` and ``measure()``, so the simulator's vehicle state machine
(arming, OFFBOARD, failsafes), its links, signing and stream scheduler run unchanged. Open loop:
``step`` does not integrate anything, it records the motor command the vehicle derived from the
setpoint (``commands``, and the ``--ground-truth`` CSV with it) and moves one grid slot (``dt``)
along the log.

Telemetry at the log's times: the log is resampled by :mod:`companion.sources.ulog` (each sample
in the slot of its own time). ``measure()`` returns the attitude block (angles and Euler-angle
rates; the rates held from their latest sample) only in a slot where an attitude sample was
logged, and the position only where a position sample was, NaN otherwise; the simulator's
telemetry builder sends no ATTITUDE / LOCAL_POSITION_NED for a NaN measurement, and
:attr:`fresh_streams` tells the simulator to send those two streams in every slot that has a
sample, whatever rate a client asked for. So ATTITUDE goes out at the log's ~94 Hz and
LOCAL_POSITION_NED at its 10 Hz, each stamped with the sample's time on the simulator's 10 ms
clock (the replay starts at the simulator's first physics step). Velocities in
LOCAL_POSITION_NED are the log's ``vx, vy, vz`` (held), or 0 when the log has none.

Before the first physics step (a lockstep simulator waits for the client's setpoints) the replay
holds the log's first values, all channels, at the scheduler's rates: the vehicle waits on the
ground as it was at the log's start, so a client can connect, see both streams and start.

At the end of the log the replay stops sending measurements (``ended``; the companion's stale
telemetry failsafe then acts, as on an autopilot whose estimator stopped) and reports it once.
"""
from __future__ import annotations

import logging

import numpy as np

from companion.base.layout import MEAS_IDX, NX, NY, PZ, VEL_IDX, Y_ATT, Y_POS, Y_RATE
from companion.sources import ulog as ul
from sim_bridge.physics import FaultSchedule

log = logging.getLogger(__name__)

_ATT = np.concatenate([Y_ATT, Y_RATE])  # the rows of y an attitude sample gives: angles and rates


class ReplayPlant:
    """A recorded flight with the plant's interface (module docstring)."""

    def __init__(self, flight: ul.FlightLog, n_motors: int):
        self.log = flight
        self.n = n_motors
        y = flight.y
        fresh = flight.fresh
        self._att_fresh = fresh[:, Y_ATT[0]]
        self._pos_fresh = fresh[:, Y_POS[0]]
        self._held = ul.zero_order_hold(np.nan_to_num(y), fresh)
        T = y.shape[0]
        vel = np.zeros((T, 3))
        if flight.velocity is not None:
            v, _ = ul.place_on_grid(flight.velocity.t_s, flight.velocity.values, T, flight.dt)
            ok = np.isfinite(v)
            vel = ul.zero_order_hold(np.nan_to_num(v), ok) if ok[:, 0].any() else vel
        self._vel = vel
        self.k = 0  # the slot being replayed
        self.t = 0.0
        self.faults = FaultSchedule(None, n_motors)
        self.u_act = np.zeros(n_motors)
        self.last_anomaly_mask = np.zeros(NY, dtype=bool)
        self.commands: list[tuple[float, np.ndarray]] = []
        self.ended = False
        self.started = False  # set by the first step: the log's own sample times from then on
        self.state = self._state(0)

    @property
    def theta(self) -> np.ndarray:
        return self.faults(self.t)

    @property
    def length(self) -> int:
        return self.log.y.shape[0]

    def _state(self, k: int) -> np.ndarray:
        h, v = self._held[k], self._vel[k]
        x = np.empty(NX)
        x[MEAS_IDX] = h
        x[VEL_IDX] = v
        return x

    def step(self, u_cmd: np.ndarray, dt: float) -> np.ndarray:
        """Record the command (not flown) and move to the next slot of the log."""
        u = np.asarray(u_cmd, dtype=float)
        self.started = True
        self.u_act = u.copy()
        self.commands.append((self.t, self.u_act))
        if len(self.commands) > 200_000:
            del self.commands[:100_000]
        self.t += dt
        if self.k + 1 < self.length:
            self.k += 1
            self.state = self._state(self.k)
        elif not self.ended:
            self.ended = True
            log.warning("replay: end of the log after %.2f s: no more measurements", self.log.duration_s)
        return self.state

    def measure(self) -> np.ndarray:
        """This slot's measurement: the log's samples where it has them, NaN elsewhere."""
        y = np.full(NY, np.nan)
        if self.ended:
            return y
        k = self.k
        if not self.started:
            return self._held[0].copy()
        if self._att_fresh[k]:
            y[_ATT] = self._held[k, _ATT]
        if self._pos_fresh[k]:
            y[Y_POS] = self._held[k, Y_POS]
        return y

    @property
    def fresh_streams(self) -> tuple[str, ...]:
        """Streams with a logged sample in this slot: sent now whatever their requested rate."""
        if self.ended or not self.started:
            return ()
        out = ("ATTITUDE",) if self._att_fresh[self.k] else ()
        return out + (("LOCAL_POSITION_NED",) if self._pos_fresh[self.k] else ())

    def sensors_ok(self) -> bool:
        """The recorded sensors are present until the log ends (a slot without a sample is not a
        sensor failure)."""
        return not self.ended

    @property
    def on_ground(self) -> bool:
        return bool(self.state[PZ] <= 0.0)


def attach(sim, path) -> ReplayPlant:
    """Put the replay of ULog ``path`` in place of ``sim``'s plant (before it runs)."""
    flight = ul.load(path, dt=sim.dt, min_duration_s=10 * sim.dt)
    plant = ReplayPlant(flight, sim.vcfg.n_motors)
    sim.plant = plant
    sim.y = plant.measure()
    sim.snapshot = sim._snapshot()
    log.info("replaying %s: %.2f s, rates from %s, attitude %d / position %d samples", path, flight.duration_s,
             flight.rate_source, int(plant._att_fresh.sum()), int(plant._pos_fresh.sum()))
    return plant
