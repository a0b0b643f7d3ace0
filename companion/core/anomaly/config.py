"""Anomaly-detector settings (:class:`AnomalyConfig`), the channel groups the three networks see
and the normalisation of the measurement channels. See :mod:`companion.core.anomaly` for the
method and ``configs/anomaly.yaml`` for the shipped values."""
from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import Field

from companion.base.config import Frozen, validate
from companion.core.model import MEAS_NAMES, NY, Y_ATT, Y_POS, Y_RATE

assert MEAS_NAMES == ("phi", "phid", "theta", "thetad", "psi", "psid", "x", "y", "z")

#: Indices into MEAS_NAMES of each network's (angle, rate, position) inputs: roll with the y
#: position, pitch with x, yaw with z.
GROUPS = np.array([[Y_ATT[0], Y_RATE[0], Y_POS[1]],
                   [Y_ATT[1], Y_RATE[1], Y_POS[0]],
                   [Y_ATT[2], Y_RATE[2], Y_POS[2]]], dtype=np.int64)
#: Normalisation divisor per channel: angles / (pi/2), rates / pi, positions / 100.
NORM = np.empty(NY)
NORM[Y_ATT] = math.pi / 2
NORM[Y_RATE] = math.pi
NORM[Y_POS] = 100.0


class AnomalyConfig(Frozen):
    """Anomaly detector settings; defaults are the paper's Table I and our detection rule."""

    method: Literal["esn", "lpf", "none"] = "esn"
    adapt: bool = Field(True, description="keep training the RLS readout online")
    seed: int = 0
    # ESN (Table I)
    n_reservoir: int = Field(50, ge=2, le=1000)
    win_scale: float = Field(0.4, gt=0)
    win_density: float = Field(0.1, gt=0, le=1)
    wres_density: float = Field(0.1, gt=0, le=1)
    spectral_radius: float = Field(0.99, gt=0)
    leak_rate: float = Field(0.1, gt=0, le=1)
    reservoir_bias: float = 0.001
    rls_forgetting: float = Field(0.9999995, gt=0.9, le=1)
    rls_alpha: float = Field(1e-6, gt=0)
    readout_input: bool = Field(False, description="append the current input to the readout features")
    washout_samples: int = Field(100, ge=0, description="training samples not used for RLS after each reset")
    # moving-average baseline
    lpf_window: int = Field(10, ge=1, le=10000)
    # detection rule
    k_sigma: float = Field(5.0, gt=0)
    spread_rate: float = Field(0.01, gt=0, le=1)
    spread_floor: float = Field(1e-5, ge=0, description="added to the threshold, normalised units")
    max_consecutive: int = Field(5, ge=1)
    resync_samples: int = Field(200, ge=0, description="samples accepted unscreened after a level change")
    warmup_samples: int = Field(300, ge=0, description="after a reset only non-finite samples are flagged (reservoir transient, 3 s at 100 Hz)")
    flagged_variance: float = Field(1e4, gt=0)

    @property
    def n_features(self) -> int:
        return self.n_reservoir + 1 + (3 if self.readout_input else 0)



#: Settings a trained detector fixes: a config given to :meth:`Detector.from_arrays` must agree
#: on these.
TRAINED_KEYS = ("method", "n_reservoir", "readout_input", "seed", "win_scale", "win_density", "wres_density",
                "spectral_radius", "leak_rate", "reservoir_bias")


def validate_cfg(data: dict, src: str = "<anomaly config>") -> AnomalyConfig:
    return validate(AnomalyConfig, data, src)
