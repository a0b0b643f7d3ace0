"""Single-motor fault isolation at onset, from the roll and pitch torque the model does not explain.

Why: the AEKF estimates six motor faults from measurements that, over the first tenths of a second
after a fault, show essentially one thing: the angular acceleration the lost thrust causes. Roll
and pitch rates see it within a step or two (a 0.3 loss on a hover motor of this hexacopter rolls
it at 7 rad/s^2, against 1.4 rad/s^2 of differentiated rate noise per sample); the thrust loss
shows in z only after 0.2-0.3 s and the yaw moment (b = 0.01 m) is fifty times weaker still. With
six unknowns and two informative rows the adaptive law spreads the fault over several motors
(measured: a 0.3 loss on motor 1 estimated as 0.3-1.0 on motors 2, 4, 5 or 6 within 0.2 s), and
the NMPC, trusting that, flips the vehicle.

What: a bank of single-fault hypotheses. Over a short window the unexplained body torque

    rho = J (a_measured - a_model)         a = d/dt of the measured roll and pitch rates, fitted
                                           as one slope by least squares over the window,
                                           a_model from the commanded thrusts and the current
                                           fault estimate (the model's own angular equations)

is compared with what an extra loss delta on motor i would cause, -delta g_i with
g_i = (1 - theta_i) u_i [A_phi,i, A_theta,i]. On a hexacopter (and any multicopter whose rotors
sit at distinct bearings) the directions g_i are distinct, so one rotor explains a torque
direction at most. A detection is declared when |rho| exceeds ``threshold_nm``, the best motor's
delta is positive and above ``min_delta`` and its fit leaves at most ``max_misfit`` of |rho|
unexplained (a torque direction between two rotors, as several simultaneous faults give, is not a
single fault: nothing is declared and the AEKF alone goes on). The detection names the motor and
its new fault level theta_i' = 1 - (1 - theta_i)(1 - delta); the pipeline hands that to the
estimator as its new starting point (:meth:`companion.core.estimation.AEKF.seed_fault`).

Symmetric faults (all motors alike, Fig. 3) move no torque and are never isolated here. A
window whose rates bend between samples by more than ``spike_sigmas`` times the noise of a second
difference holds a spike, not a fault, and is not fitted (measured: 2-sigma rate spikes of the
sensor-fault flights were otherwise isolated as motor faults 23 times in 100 s, and the flights
that followed flipped).
Pure: arrays in, a detection out.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from companion.core.jit import kernel

from companion.core.model import RATE_IDX, Y_RATE, Model

RATE_ROWS = (int(Y_RATE[0]), int(Y_RATE[1]))  # phid, thetad in the measurement y
_RATE_ROWS = np.array(RATE_ROWS)  # (an index array: a list is converted on every use)


# The window's arithmetic as compiled kernels: per step it is a few hundred small array
# operations, which as numpy calls took 145 us of a live step (median, realistic hover); the
# decisions stay in Python below.
@kernel
def _unexplained_kernel(R, E, U, TH, lo, hi, A, p, dt, max_bend, slope, J, d, rho):
    """What the model leaves of rows lo..hi-1 of the window (see :meth:`OnsetIsolator._unexplained`):
    fills ``d`` (w x 2) and ``rho`` (2); False when the window holds a spike."""
    jxx, jyy, jzz = p[2], p[3], p[4]
    w = hi - lo
    n = U.shape[1]
    c0 = 0.0
    c1 = 0.0
    for k in range(w):
        r = lo + k
        if k > 0:
            w1 = 0.0
            w2 = 0.0
            for i in range(n):
                f = U[r, i] * (1.0 - TH[lo, i])
                w1 += A[1, i] * f
                w2 += A[2, i] * f
            c0 += (E[r, 1] * E[r, 2] * (jyy - jzz) / jxx + w1 / jxx) * dt
            c1 += (E[r, 0] * E[r, 2] * (jzz - jxx) / jyy + w2 / jyy) * dt
        d[k, 0] = R[r, 0] - c0
        d[k, 1] = R[r, 1] - c1
    for a in range(2):
        bend = 0.0
        for k in range(2, w):
            bend = max(bend, abs(d[k, a] - 2.0 * d[k - 1, a] + d[k - 2, a]))
        if bend > max_bend[a]:
            return False
    for a in range(2):
        acc = 0.0
        for k in range(w):
            acc += slope[k] * d[k, a]
        rho[a] = J[a] * acc
    return True


@kernel
def _single_kernel(rho, U, C, lo, hi, theta0, G, u_floor):
    """The single-rotor hypotheses on the window's constant torque: (motor, delta, misfit) of the
    best one with a positive delta (motor -1: none); a rotor whose thrust ``U`` or command ``C`` in
    the window fell below ``u_floor`` is none (``spinup_thrust_n``)."""
    n = U.shape[1]
    mag = math.hypot(rho[0], rho[1])
    best, best_delta, best_misfit = -1, 0.0, 0.0
    for i in range(n):
        u = 0.0
        low = False
        for r in range(lo, hi):
            u += U[r, i]
            if U[r, i] < u_floor or C[r, i] < u_floor:
                low = True
        if low:
            continue
        u /= hi - lo
        g0 = (1.0 - theta0[i]) * u * G[0, i]
        g1 = (1.0 - theta0[i]) * u * G[1, i]
        gg = g0 * g0 + g1 * g1
        if gg <= 1e-12:
            continue
        delta = -(rho[0] * g0 + rho[1] * g1) / gg
        misfit = math.hypot(rho[0] + delta * g0, rho[1] + delta * g1) / mag
        if delta > 0 and (best < 0 or misfit < best_misfit):
            best, best_delta, best_misfit = i, delta, misfit
    return best, best_delta, best_misfit


@kernel
def _pair_kernel(d, U, lo, hi, theta0, rho, Q, G, J, dt, wn, ii, jj, pair_score, pair_steady):
    """The pair test's scores on the window (see :meth:`OnsetIsolator._pair`): fills each pair's
    score at a full loss and its steady-torque residual; returns (the best single rotor's score at
    a scale in [0, 1], what the window leaves unexplained)."""
    W = hi - lo
    n = U.shape[1]
    h = 1.0 - theta0
    # the rates a full loss of each rotor leaves, a constant and a slope taken out, in noise units
    P1 = np.zeros((n, 2 * W))
    col = np.empty(W)
    for i in range(n):
        for a in range(2):
            acc = 0.0
            col[0] = 0.0
            for k in range(1, W):
                acc += -(U[lo + k, i] * h[i]) * G[a, i] / J[a] * dt
                col[k] = acc
            q0 = 0.0
            q1 = 0.0
            for k in range(W):
                q0 += Q[k, 0] * col[k]
                q1 += Q[k, 1] * col[k]
            for k in range(W):
                P1[i, 2 * k + a] = (col[k] - Q[k, 0] * q0 - Q[k, 1] * q1) * wn[a]
    dp = np.empty(2 * W)
    for a in range(2):
        q0 = 0.0
        q1 = 0.0
        for k in range(W):
            q0 += Q[k, 0] * d[k, a]
            q1 += Q[k, 1] * d[k, a]
        for k in range(W):
            dp[2 * k + a] = (d[k, a] - Q[k, 0] * q0 - Q[k, 1] * q1) * wn[a]
    # the uniform loss of every rotor taken out of the data and of every hypothesis
    Pu = np.zeros(2 * W)
    for i in range(n):
        for m in range(2 * W):
            Pu[m] += P1[i, m]
    nu = 0.0
    for m in range(2 * W):
        nu += Pu[m] * Pu[m]
    if nu > 1e-12:
        c = 0.0
        for m in range(2 * W):
            c += dp[m] * Pu[m]
        for m in range(2 * W):
            dp[m] -= c / nu * Pu[m]
        for i in range(n):
            c = 0.0
            for m in range(2 * W):
                c += P1[i, m] * Pu[m]
            for m in range(2 * W):
                P1[i, m] -= c * Pu[m] / nu
    singles = -math.inf
    for i in range(n):
        pp = 0.0
        dpp = 0.0
        for m in range(2 * W):
            pp += P1[i, m] * P1[i, m]
            dpp += P1[i, m] * dp[m]
        sc = 0.0
        if pp > 1e-12:
            sc = min(max(dpp / pp, 0.0), 1.0)
            sc = 2.0 * sc * dpp - sc * sc * pp
        singles = max(singles, sc)
    for k in range(ii.shape[0]):
        i, j = ii[k], jj[k]
        pp = 0.0
        dpp = 0.0
        for m in range(2 * W):
            v = P1[i, m] + P1[j, m]
            pp += v * v
            dpp += v * dp[m]
        pair_score[k] = 2.0 * dpp - pp if pp > 1e-12 else 0.0
        # the window's constant torque less what the stopped pair leaves (rows after the first)
        s0 = rho[0]
        s1 = rho[1]
        for c in (i, j):
            u = 0.0
            for r in range(lo + 1, hi):
                u += U[r, c] * h[c]
            u /= hi - lo - 1
            s0 += u * G[0, c]
            s1 += u * G[1, c]
        pair_steady[k] = math.hypot(s0, s1)
    total = 0.0
    for m in range(2 * W):
        total += dp[m] * dp[m]
    return singles, total


@dataclass(frozen=True)
class Isolation:
    """A single-motor fault found at onset: motor index (0-based), the estimate it was tested
    against, the motor's new fault level, the unexplained torque and the fraction of it left."""

    motor: int
    theta0: np.ndarray  # the fault estimate the hypotheses were tested against (window start)
    theta_after: float  # motor's new fault level
    torque_nm: tuple[float, float]
    misfit: float
    partner: int | None = None  # an opposite pair stopped: the other rotor (both at theta_after 1)


class OnsetIsolator:
    """The single-fault hypothesis bank (see the module docstring); one :meth:`step` per period."""

    def __init__(self, model: Model, cfg, rate_sigma=(0.01, 0.01)):
        self.model, self.cfg = model, cfg
        # a window whose rate sequence jumps by more than this between samples (second difference)
        # holds a spike, not a fault: an onset bends the sequence by a dt at most (0.24 rad/s for a
        # stopped hover rotor of this vehicle), a 2-sigma spike of 0.4 rad/s bends it by 0.8
        self.max_bend = cfg.spike_sigmas * np.sqrt(6.0) * np.asarray(rate_sigma, float)
        self.n = model.n_motors
        self.window = int(cfg.window_steps)
        self.J = np.array([model.params[2], model.params[3]])
        self._A = np.ascontiguousarray(model.A, dtype=float)
        self.G = np.ascontiguousarray(model.A[1:3], dtype=float)  # roll, pitch rows of the allocation
        self._slope = {}  # per window length: the least-squares slope of a sampled sequence [1/s]
        self._basis = {}  # per window length: an orthonormal basis of a constant and a slope (W x 2)
        self.n_isolations = 0
        self.pairs = model.opposite_pairs() if getattr(cfg, "pairs", False) else ()
        self._pair_cols = (np.array([i for i, _ in self.pairs], dtype=np.int64),
                           np.array([j for _, j in self.pairs], dtype=np.int64))
        self._sigma = np.asarray(rate_sigma, float)
        self._pair_run: tuple[int, int] | None = None  # the pair the last windows chose, and how often
        self._pair_count = 0
        self.reset(warmup=True)

    @property
    def pair_window(self) -> int:
        """The pair test's window [steps] (``pair_window_steps``, 0: the single-rotor test's)."""
        return int(getattr(self.cfg, "pair_window_steps", 0) or self.window)

    @property
    def _keep(self) -> int:
        """Rows kept: the longer of the two tests' windows."""
        return max(self.window, self.pair_window) if self.pairs else self.window

    def reset(self, warmup: bool = False) -> None:
        """Empty the window; ``warmup``: also hold off for ``warmup_s`` (after the estimator
        restarted, its own transient is not a fault)."""
        # the window, oldest row first, as arrays (a step shifts them by one row): per step the
        # measured (phid, thetad), the estimate's (phid, thetad, psid), the thrusts, the fault estimate
        k, n = self._keep, self.n
        self._R, self._E = np.zeros((k, 2)), np.zeros((k, 3))
        self._U, self._C, self._TH = np.zeros((k, n)), np.zeros((k, n)), np.zeros((k, n))
        self._n_rows = 0
        self._hold = int(round(self.cfg.warmup_s / self.model.dt)) if warmup else 0
        self._pair_run, self._pair_count = None, 0
        # the smallest entry of the fault estimate over the last pair_quiet_s (a ring, one per step)
        self._floor = np.full(max(1, int(round(getattr(self.cfg, "pair_quiet_s", 0.0) / self.model.dt))), np.nan)
        self._floor_i = 0

    def step(self, y: np.ndarray, x_prev: np.ndarray, u_applied: np.ndarray, theta_hat: np.ndarray,
             u_command: np.ndarray | None = None, pairs: bool = True) -> Isolation | None:
        """One period: ``y`` the measurement (9 channels, NaN = missing), ``x_prev`` the estimate the
        step started from (its rates enter the model's coupling terms), ``u_applied`` the thrusts
        applied over the step, ``theta_hat`` the current fault estimate (clipped to [0, 1]);
        ``u_command`` the commands behind them (None: ``u_applied``), for ``spinup_thrust_n``;
        ``pairs`` False: no pair test this step (the caller has no evidence of a pair's lost
        thrust: ``pair_drop_cusum``).

        The hypotheses are tested against the fault estimate of the window's first step (``theta0``
        of the detection): what the adaptive law did inside the window, on the very data being
        tested, is not trusted."""
        r = np.asarray(y, float)[_RATE_ROWS]
        x_prev = np.asarray(x_prev, float)
        if not (np.isfinite(r).all() and np.isfinite(u_applied).all() and np.isfinite(x_prev).all()
                and np.isfinite(theta_hat).all()):
            self._n_rows = 0  # a gap (a missing sample) breaks the slope fit, not the hold-off
            return None
        self._push(r, x_prev[RATE_IDX], u_applied, u_applied if u_command is None else u_command, theta_hat)
        if self.pairs:  # (only the pair test reads it)
            floor = self._floor
            self._floor_i = (self._floor_i + 1) % floor.size
            floor[self._floor_i] = np.asarray(theta_hat, float).min()
        if self._hold > 0:
            self._hold -= 1
            return None
        if self._n_rows < self.window:
            return None
        m, c = self.model, self.cfg
        lim = getattr(c, "max_rate_radps", None)
        if lim is not None and np.abs(self._E[:self._n_rows]).max() > lim:
            return None  # the kept rows (either test's window) hold a tumble: beyond the model (``max_rate_radps``)
        win = self._unexplained(self.window)
        if win is None:
            return None  # a spike (a sensor fault the detector let through), not a torque
        d, lo, theta0, rho = win
        mag = float(np.hypot(*rho))
        if self.pairs and self._n_rows >= self.pair_window:
            if not pairs or self._estimate_moving():
                self._pair_run, self._pair_count = None, 0
            else:
                pw = win if self.pair_window == self.window else self._unexplained(self.pair_window)
                pair = None if pw is None else self._pair(*pw)
                if pair is not None:
                    return pair
        if mag < c.threshold_nm:
            return None
        i, delta, misfit = _single_kernel(rho, self._U, self._C, lo, self._n_rows, theta0, self.G,
                                          float(getattr(c, "spinup_thrust_n", 0.0)))
        if i < 0 or misfit > c.max_misfit or delta < c.min_delta:
            return None
        th0 = float(theta0[i])
        th1 = float(min(1.0, 1.0 - (1.0 - th0) * (1.0 - min(delta, 1.0))))
        self._hold = int(round(c.holdoff_s / m.dt))
        self._n_rows = 0
        self.n_isolations += 1
        return Isolation(motor=i, theta0=theta0.copy(), theta_after=th1, torque_nm=(float(rho[0]), float(rho[1])),
                         misfit=misfit)

    def _estimate_moving(self) -> bool:
        """Whether the fault estimate's uniform part (its smallest entry) has risen by more than
        ``pair_quiet_rise`` within the last ``pair_quiet_s``: the adaptive law is still learning a
        large uniform loss, and the pair test, made against the estimate, waits (the reason is
        :class:`~companion.core.estimation.IsolationConfig`'s ``pair_quiet_s``)."""
        c = self.cfg
        if getattr(c, "pair_quiet_s", 0.0) <= 0.0:
            return False
        f = self._floor
        return bool(f[self._floor_i] - np.nanmin(f) > c.pair_quiet_rise)  # (the newest entry is finite)

    def _push(self, r, rates, u, cmd, theta) -> None:
        """Append one step's row to the window (the oldest row drops out once it is full)."""
        i = self._n_rows
        if i == self._keep:
            for b in (self._R, self._E, self._U, self._C, self._TH):
                b[:-1] = b[1:]
            i -= 1
        else:
            self._n_rows += 1
        self._R[i], self._E[i], self._U[i], self._C[i], self._TH[i] = r, rates, u, cmd, theta

    def _unexplained(self, w: int) -> tuple | None:
        """What the model leaves of the last ``w`` steps' roll and pitch rates: (d: w x 2, lo: the
        window's first row in the kept rows, theta0: the fault estimate of that step, rho: the
        constant torque the model does not explain [N m]); None when the window holds a spike.

        The model's angular accelerations (eq. 1) from the thrusts applied and theta0, row j acting
        from sample j-1 to sample j; the rates minus their integral: the slope of what is left is
        the acceleration the model does not explain (``_unexplained_kernel``)."""
        m = self.model
        lo = self._n_rows - w
        theta0 = self._TH[lo].copy()
        if w not in self._slope:
            k = np.arange(w) - 0.5 * (w - 1)
            self._slope[w] = k / (k @ k) / m.dt
        d, rho = np.empty((w, 2)), np.empty(2)
        if not _unexplained_kernel(self._R, self._E, self._U, self._TH, lo, self._n_rows, self._A, m.params, m.dt,
                                   self.max_bend, self._slope[w], self.J, d, rho):
            return None
        return d, lo, theta0, rho

    def _pair(self, d: np.ndarray, lo: int, theta0: np.ndarray, rho: np.ndarray) -> Isolation | None:
        """The opposite-pair hypotheses on this window (``d``: the roll and pitch rates the model
        does not explain, W x 2; the thrusts applied are the kept rows from ``lo``).

        A stopped pair moves no torque at equal thrusts: what it leaves unexplained is
        (u_i - u_j) G_i, the pair's own thrust difference along the pair's arm, and that difference
        is whatever the controller and the excitation command from step to step. The test is on
        that time course: each hypothesis's integrated rates and ``d``, each with a constant rate
        and a constant acceleration taken out (the model error and turbulence of a vehicle that is
        not its own model) and a uniform loss of every rotor taken out (below), in rate-noise
        units; a hypothesis's score is the residual sum of squares it takes out of ``d``.

        - A pair is scored at a full loss (scale 1): a stopped pair loses exactly its thrust, and a
          pattern of the right course but the wrong size is not a stopped pair.
        - A single rotor is scored at its best scale up to 1 (a partial loss or a stopped rotor).
          The roll command moves a pair's two thrusts apart symmetrically, so a rotor's own
          pattern runs parallel to its pair's at half the size: only a loss beyond total would
          explain a stopped pair, and the cap keeps that from happening.

        A pair is chosen when its score is at least ``pair_chi2`` and ``pair_min_fraction`` of what
        the window leaves unexplained, above every single rotor's and
        every other pair's, the window's constant torque is the pair's within
        ``stopped_threshold_nm``, in ``pair_confirm_steps`` windows in a row."""
        c, m = self.cfg, self.model
        W = d.shape[0]
        Q = self._basis.get(W)
        if Q is None:
            k = np.arange(W, dtype=float)
            Q = self._basis[W] = np.ascontiguousarray(np.linalg.qr(np.column_stack([np.ones(W), k - k.mean()]))[0])
        # The rates a full loss of each rotor leaves, in noise units; a loss of several rotors
        # leaves the sum of theirs (the model is linear in the lost thrusts); each with a constant
        # and a slope taken out, per axis. A uniform loss on every rotor (Fig. 3's symmetric fault)
        # leaves theta times the commanded torque, the sum of the three pairs' patterns, which each
        # pair's pattern fits in part: measured on the realistic plant, a uniform 0.5 loss was
        # named as pair 5+6 stopped 0.12 s after (and with a uniform hypothesis merely scored beside
        # the pairs, still 0.23 s after in 1-2 trials of 5). So the uniform loss, at whatever level,
        # is taken out of the data and of every hypothesis like the constant and the slope: what a
        # pair is scored on is what no uniform loss explains (for a stopped pair, two thirds of its
        # pattern; for a uniform loss, nothing but noise). Scores (``_pair_kernel``): a pair's at
        # scale 1, a single rotor's at its best scale in [0, 1].
        ii, jj = self._pair_cols
        sc, steady_all = np.empty(len(self.pairs)), np.empty(len(self.pairs))
        singles, total = _pair_kernel(d, self._U, lo, self._n_rows, theta0, rho, Q, self.G, self.J, m.dt,
                                      1.0 / self._sigma, ii, jj, sc, steady_all)
        order = sorted(range(len(self.pairs)), key=lambda k: (sc[k], self.pairs[k]), reverse=True)
        best, pr = float(sc[order[0]]), self.pairs[order[0]]
        others = max([singles] + [float(sc[k]) for k in order[1:]])
        # the constant torque of the window must be the pair's too: taking the slope out leaves a
        # stopped single rotor (0.45-0.8 N m, constant) only the kink of its onset, which any
        # pattern fits a little (measured: rotor 1 stopped, pair 3+4 named 0.05 s later)
        steady = float(steady_all[order[0]])
        # and most of what the window leaves unexplained: on a manoeuvre the model error leaves a
        # coloured residual (several times the noise) that a pair's pattern fits by chance a
        # little (measured: a healthy realistic lemniscate, pair 5+6 named with 30-38 % of it)
        if not (best >= c.pair_chi2 and best >= c.pair_min_fraction * total and best > others
                and steady < c.stopped_threshold_nm):
            self._pair_run, self._pair_count = None, 0
            return None
        self._pair_count = self._pair_count + 1 if self._pair_run == pr else 1
        self._pair_run = pr
        if self._pair_count < c.pair_confirm_steps:
            return None
        i, j = pr
        self._hold = int(round(c.holdoff_s / m.dt))
        self._n_rows = 0
        self._pair_run, self._pair_count = None, 0
        self.n_isolations += 1
        return Isolation(motor=i, theta0=theta0.copy(), theta_after=1.0, torque_nm=(float(rho[0]), float(rho[1])),
                         misfit=float(max(0.0, 1.0 - best / max(total, 1e-12))), partner=j)


def warm_kernels(model: Model) -> None:
    """Compile (or load from the cache) the window kernels with the argument types a flight
    passes, through a throwaway isolator's own methods: the isolator runs its first window seconds
    into a flight, which must not be where a kernel compiles (companion.app.warmup)."""
    from companion.core.estimation import IsolationConfig

    iso = OnsetIsolator(model, IsolationConfig(pairs=True))
    iso._U[:] = 1.0
    iso._n_rows = iso._keep
    d, lo, theta0, rho = iso._unexplained(iso.window)  # a still window: no spike
    _single_kernel(rho + 0.1, iso._U, iso._C, lo, iso._n_rows, theta0, iso.G, 0.0)
    if iso.pairs:
        iso._pair(d, lo, theta0, rho)


__all__ = ["OnsetIsolator", "Isolation", "warm_kernels"]
