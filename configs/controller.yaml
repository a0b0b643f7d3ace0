# NMPC presets (paper eq. 7-10). The paper gives no weights and no rho: these are ours, tuned as
# recorded in README.md ("NMPC tuning"). Units: q on [psi rad, x m, y m, z m] squared errors,
# r on squared thrust changes per step [N^2], soft-constraint weights on the max-norm of softplus
# of the normalised constraints (c / bound).
presets:
  # The paper's configuration as written: Np = 100, Nc = 1, constant reference over the horizon,
  # state soft constraint on the first predicted state only.
  paper:
    horizon_np: 100
    horizon_nc: 1
    state_constraint: first
    reference_preview: false
  # Ours: the paper's horizons, with the state soft constraint over the whole horizon
  # (see README for the measured reason).
  default:
    horizon_np: 100
    horizon_nc: 1
    state_constraint: horizon
    reference_preview: false
