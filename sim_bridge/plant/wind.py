"""Wind: a constant mean, discrete 1-cosine gusts and Dryden turbulence (MIL-F-8785C, low altitude).

The turbulence is three shaping filters driven by white noise, discretised exactly for the step
dt (zero-order hold of the output between steps): for each filter dx = A x dt + B dW, the
stationary covariance P solves A P + P A' + B B' = 0, the step is x+ = e^{A dt} x + L n with
L L' = P - e^{A dt} P e^{A' dt} and n ~ N(0, I); the output y = C x is scaled so that C P C' is
the spec's sigma^2. The state starts from the stationary distribution, so a sample is stationary
from t = 0. With T = L / V (scale length over advection speed), the spec's spectra give the
autocorrelations

    R_u(tau) = sigma_u^2 exp(-tau / T_u)
    R_v(tau) = sigma_v^2 (1 - tau / (2 T_v)) exp(-tau / T_v)        (w likewise)

(first-order longitudinal filter; (1 + sqrt(3) T s) / (1 + T s)^2 lateral and vertical).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.linalg import expm, solve_continuous_lyapunov

from sim_bridge.plant.config import FT, Gust, Turbulence, WindConfig


def dryden_parameters(t: Turbulence, mean_speed_mps: float) -> dict:
    """Scale lengths [m], intensities [m/s] and the advection speed [m/s] of the low-altitude
    Dryden model at ``t.altitude_m``."""
    h = t.altitude_m / FT
    d = 0.177 + 0.000823 * h
    L_w = h * FT
    L_u = h / d ** 1.2 * FT
    sw = 0.1 * t.w20_mps
    su = sw / d ** 0.4
    V = t.advection_speed_mps if t.advection_speed_mps is not None else mean_speed_mps
    return {"L_u_m": L_u, "L_v_m": L_u, "L_w_m": L_w, "sigma_u_mps": su, "sigma_v_mps": su,
            "sigma_w_mps": sw, "V_mps": V}


def _filter(T: float, second_order: bool):
    """(A, B, C) of the Dryden shaping filter with time constant T, C not yet scaled."""
    if not second_order:
        return np.array([[-1.0 / T]]), np.array([[1.0]]), np.array([[1.0]])
    A = np.array([[0.0, 1.0], [-1.0 / T ** 2, -2.0 / T]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[1.0 / T ** 2, math.sqrt(3.0) / T]])
    return A, B, C


class DrydenTurbulence:
    """Seeded Dryden turbulence in the wind axes (u along the mean wind, v across, w down)."""

    BLOCK = 4096

    def __init__(self, t: Turbulence, mean_speed_mps: float, rng: np.random.Generator):
        self.params = dryden_parameters(t, mean_speed_mps)
        p = self.params
        V = p["V_mps"]
        self.T = np.array([p["L_u_m"] / V, p["L_v_m"] / V, p["L_w_m"] / V])
        sig = np.array([p["sigma_u_mps"], p["sigma_v_mps"], p["sigma_w_mps"]])
        self.A = np.zeros((5, 5))
        self.B = np.zeros((5, 5))
        self.C = np.zeros((3, 5))
        self.P = np.zeros((5, 5))
        blocks = [(0, 1, False), (1, 3, True), (3, 5, True)]
        for k, (a, b, second) in enumerate(blocks):
            A, B, C = _filter(self.T[k], second)
            P = solve_continuous_lyapunov(A, -B @ B.T)
            C = C * (sig[k] / math.sqrt(float((C @ P @ C.T)[0, 0])))
            self.A[a:b, a:b] = A
            self.B[a:b, a:b] = B @ B.T
            self.C[k, a:b] = C
            self.P[a:b, a:b] = P
        self.rng = rng
        self.x = self._sqrtm(self.P) @ rng.standard_normal(5)
        self._dt = None
        self._buf = np.empty((0, 5))
        self._k = 0

    @staticmethod
    def _sqrtm(S: np.ndarray) -> np.ndarray:
        ev, V = np.linalg.eigh(0.5 * (S + S.T))
        return V * np.sqrt(np.clip(ev, 0.0, None))

    def _discretise(self, dt: float) -> None:
        self.Ad = expm(self.A * dt)
        self.Ld = self._sqrtm(self.P - self.Ad @ self.P @ self.Ad.T)
        self._dt = dt

    def output(self) -> np.ndarray:
        return self.C @ self.x

    def step(self, dt: float, axes: np.ndarray | None = None) -> np.ndarray:
        """Advance by dt (exact); return the new [u, v, w] in m/s (rotated by ``axes`` if given)."""
        if dt != self._dt:
            self._discretise(dt)
        if self._k >= len(self._buf):
            self._buf = self.rng.standard_normal((self.BLOCK, 5))
            self._k = 0
        out = np.empty(3)
        _dryden_step(self.x, self.Ad, self.Ld, self._buf[self._k], self.C, _EYE if axes is None else axes, out)
        self._k += 1
        return out


_EYE = np.eye(3)


@njit(cache=True)
def _dryden_step(x, Ad, Ld, n, C, axes, out):
    """x <- Ad x + Ld n in place; out = axes C x."""
    m = x.shape[0]
    y = np.empty(m)
    for i in range(m):
        acc = 0.0
        for j in range(m):
            acc += Ad[i, j] * x[j] + Ld[i, j] * n[j]
        y[i] = acc
    x[:] = y
    c = np.empty(3)
    for i in range(3):
        acc = 0.0
        for j in range(m):
            acc += C[i, j] * y[j]
        c[i] = acc
    for i in range(3):
        out[i] = axes[i, 0] * c[0] + axes[i, 1] * c[1] + axes[i, 2] * c[2]


@njit(cache=True)
def _sample(t, base, G, out):
    """out = base + the sum of the gusts in G (rows: t0, T, A_N, A_E, A_D, shape 0 pulse / 1 step)."""
    for j in range(3):
        out[j] = base[j]
    for g in range(G.shape[0]):
        tau = t - G[g, 0]
        if tau <= 0.0:
            continue
        T = G[g, 1]
        if G[g, 5] == 0.0:
            if tau >= T:
                continue
            f = 0.5 * (1.0 - math.cos(2.0 * math.pi * tau / T))
        else:
            f = 1.0 if tau >= T else 0.5 * (1.0 - math.cos(math.pi * tau / T))
        for j in range(3):
            out[j] += f * G[g, 2 + j]


def gust_value(g: Gust, t: float) -> np.ndarray:
    """The gust's NED velocity at time t (the plant's own kernel, for one gust)."""
    G = np.array([[g.t_start_s, g.duration_s, *g.amplitude_ned_mps, 0.0 if g.shape == "pulse" else 1.0]])
    out = np.empty(3)
    _sample(t, np.zeros(3), G, out)
    return out


class Wind:
    """Wind velocity in NED: mean + gusts + turbulence rotated from the wind axes.

    ``sample(t)`` gives the wind at t; ``advance(dt)`` moves the turbulence on (call once per plant
    step, after sampling the value to hold over that step)."""

    def __init__(self, cfg: WindConfig, rng: np.random.Generator):
        self.cfg = cfg
        self.mean = np.asarray(cfg.mean_ned_mps, float)
        speed = math.hypot(self.mean[0], self.mean[1])
        hdg = math.atan2(self.mean[1], self.mean[0]) if speed > 0 else 0.0
        c, s = math.cos(hdg), math.sin(hdg)
        # columns: u (along the mean wind), v (across, to its right), w (down)
        self.axes = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self.turb = DrydenTurbulence(cfg.turbulence, speed, rng) if cfg.turbulence is not None else None
        self.turb_ned = self.axes @ self.turb.output() if self.turb else np.zeros(3)
        self.gusts = list(cfg.gusts)
        self.G = np.array([[g.t_start_s, g.duration_s, *g.amplitude_ned_mps, 0.0 if g.shape == "pulse" else 1.0]
                           for g in self.gusts], dtype=float).reshape(-1, 6)
        self._base = self.mean + self.turb_ned

    @property
    def active(self) -> bool:
        return bool(np.any(self.mean != 0.0) or self.gusts or self.turb is not None)

    def sample(self, t: float, out: np.ndarray | None = None) -> np.ndarray:
        out = np.empty(3) if out is None else out
        _sample(t, self._base, self.G, out)
        return out

    def advance(self, dt: float) -> None:
        if self.turb is not None:
            self.turb_ned = self.turb.step(dt, self.axes)
            self._base = self.mean + self.turb_ned
