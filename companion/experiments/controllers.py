"""The controllers an experiment can fly, behind the one interface the pipeline drives.

:class:`companion.core.pipeline.FTCPipeline` calls ``solve(x0, u_prev, theta, ref, budget_ms)``
and reads ``cfg`` (reference horizon, excitation) and ``reset(u0)``: the NMPC's interface.
:class:`CascadeSolver` puts the PX4-style cascade behind it, so the same flights, estimators,
detectors and campaigns fly either controller.
"""
from __future__ import annotations

import math
import time

import numpy as np

from companion.base.config import load, NMPCConfig
from companion.core.cascade import CascadeConfig, CascadeStatus, PX4Cascade
from companion.core.model import Model
from companion.core.nmpc import NMPC, NMPCResult, SolveStatus

CONTROLLER_KINDS = ("nmpc", "px4-cascade")


class CascadeSolver:
    """The cascade with the NMPC's ``solve`` signature.

    The reference horizon it asks the pipeline for is three steps sampled ahead: the position
    setpoint, and by finite differences the velocity and acceleration feedforward a PX4
    trajectory setpoint carries. The fault estimate ``theta`` is ignored (stock PX4 has none).
    The result is CONVERGED with the cascade's thrusts, or INVALID_INPUT with the hover trim;
    the thrusts are always finite and within the motor bounds.
    """

    def __init__(self, model: Model, cfg: CascadeConfig | None = None):
        self.model = model
        self.cascade_cfg = cfg or load("cascade")
        self.cascade = PX4Cascade(model, self.cascade_cfg)
        # What the pipeline reads of an NMPC config: a 3-step previewed reference, no excitation.
        self.cfg = NMPCConfig(preset=self.cascade_cfg.name, horizon_np=3, horizon_nc=1, reference_preview=True)
        self.n_solves = 0
        self.n_failed = 0

    def reset(self, u0: np.ndarray | None = None) -> None:
        self.cascade.reset()

    def fallback(self, theta=None) -> np.ndarray:
        return self.model.hover_thrust()

    def solve(self, x0, u_prev, theta, ref, budget_ms: float | None = None, disturbance=None,
              u_now=None) -> NMPCResult:
        # ``disturbance`` (the estimator's external acceleration) is not used: the cascade's
        # velocity PID integrates its own way out of a steady force, as PX4's does; nor is
        # ``u_now`` (the thrusts acting through the motor lag): PX4's rate loop does not model it
        t0 = time.perf_counter()
        self.n_solves += 1
        dt = self.model.dt
        try:
            r = np.asarray(ref, float)
            if r.ndim != 2 or r.shape[0] < 3 or r.shape[1] != 4:
                raise ValueError(f"reference must be at least 3 x 4 ([psi x y z] per step), got {r.shape}")
        except (TypeError, ValueError) as err:
            return self._result(self.fallback(), SolveStatus.INVALID_INPUT, t0, str(err))
        v_ff = (r[1, 1:] - r[0, 1:]) / dt
        a_ff = (r[2, 1:] - 2 * r[1, 1:] + r[0, 1:]) / dt ** 2
        pos_sp = r[0, 1:] - v_ff * dt  # the reference at the time of the state (ref starts one step ahead)
        out = self.cascade.update(x0, pos_sp, r[0, 0], v_ff, a_ff)
        if out.status is CascadeStatus.OK:  # the message names the axes a saturated allocation cut
            return self._result(out.u, SolveStatus.CONVERGED, t0, out.message)
        self.n_failed += 1
        return self._result(out.u, SolveStatus.INVALID_INPUT, t0, out.message)

    def _result(self, u, status, t0, msg: str = "") -> NMPCResult:
        u = np.clip(np.nan_to_num(np.asarray(u, float), nan=0.0), self.model.u_min, self.model.u_max)
        return NMPCResult(u=u, status=status, cost=math.nan, n_eval=1, solve_ms=(time.perf_counter() - t0) * 1e3,
                          zeta=u.copy(), message=msg)


def make_controller(kind: str, model: Model, nmpc_cfg: NMPCConfig | None = None,
                    cascade_cfg: CascadeConfig | None = None):
    """The solver the pipeline drives for ``kind`` (one of :data:`CONTROLLER_KINDS`)."""
    if kind == "nmpc":
        if nmpc_cfg is None:
            raise ValueError("controller kind 'nmpc' needs an NMPC config (a preset of configs/controller.yaml)")
        return NMPC(model, nmpc_cfg)
    if kind == "px4-cascade":
        return CascadeSolver(model, cascade_cfg)
    raise ValueError(f"unknown controller kind {kind!r}: expected one of {', '.join(CONTROLLER_KINDS)}")
