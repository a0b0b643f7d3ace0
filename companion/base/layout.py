"""The 12-state and 9-measurement layout of the paper's model (section II-A), as index constants.

State (paper eq. 1), z-up NWU/FLU::

    X = [phi(0) phid(1) theta(2) thetad(3) psi(4) psid(5) x(6) xd(7) y(8) yd(9) z(10) zd(11)]

The controller's model (:mod:`companion.core.model`) re-exports these; sim-bridge's vehicle
shell, telemetry and plant adapter read the same layout here, without importing the core.
"""
from __future__ import annotations

import numpy as np

NX = 12
NY = 9
#: Named state indices (the layout above): ``x[PZ]`` is the altitude, ``x[POS_IDX]`` the position.
PHI, PHID, THETA, THETAD, PSI, PSID, PX, VX, PY, VY, PZ, VZ = range(NX)
ATT_IDX = np.array([PHI, THETA, PSI], dtype=np.int64)      # roll, pitch, yaw [rad]
RATE_IDX = np.array([PHID, THETAD, PSID], dtype=np.int64)  # their rates [rad/s]
POS_IDX = np.array([PX, PY, PZ], dtype=np.int64)           # position [m], z up
VEL_IDX = np.array([VX, VY, VZ], dtype=np.int64)           # velocity [m/s]
#: The measured states, in the order of the measurement vector y (paper: attitude, rates, position).
MEAS_IDX = np.array([PHI, PHID, THETA, THETAD, PSI, PSID, PX, PY, PZ], dtype=np.int64)
#: Rows of y (paper eq. 3, the rows of C): attitude, rates and position (y[Y_POS] is the measured position).
Y_ATT = np.array([0, 2, 4], dtype=np.int64)
Y_RATE = np.array([1, 3, 5], dtype=np.int64)
Y_POS = np.array([6, 7, 8], dtype=np.int64)
# gamma = H X (paper eq. 6): psi, x, y, z.
TRACK_IDX = np.array([PSI, PX, PY, PZ], dtype=np.int64)
STATE_NAMES = ("phi", "phid", "theta", "thetad", "psi", "psid", "x", "xd", "y", "yd", "z", "zd")
MEAS_NAMES = ("phi", "phid", "theta", "thetad", "psi", "psid", "x", "y", "z")
