# Sensor-anomaly detector (paper section II-D, Table I); see companion/core/anomaly/ and
# docs/anomaly.md. Internal units are normalised: angles/(pi/2), rates/pi, positions/100.
# Trained weights: configs/detectors/<method>_default.npz, loaded by default (regenerate with
# `companion experiment train-detector [--kind lpf]`); the file fixes the network settings below.
method: esn              # esn | lpf (moving average, the paper's baseline) | none (flag NaN/inf only)
adapt: true              # keep RLS-training the readout online (false: frozen after training)
seed: 0
# ESN, Table I
n_reservoir: 50
win_scale: 0.4           # Win ~ U[-0.4, 0.4]
win_density: 0.1         # 90 % zeros
wres_density: 0.1        # Wres ~ U[-1, 1], 90 % zeros, then scaled to the spectral radius
spectral_radius: 0.99
leak_rate: 0.1
reservoir_bias: 0.001
rls_forgetting: 0.9999995
rls_alpha: 1.0e-6        # P0 = I / alpha
readout_input: false     # features [A; 1] (paper's N = Wout A plus a bias); true adds the input
washout_samples: 100
# moving-average baseline
lpf_window: 10
# detection rule (ours): flag |delta| > k_sigma * spread + spread_floor
k_sigma: 5.0
spread_rate: 0.01        # EWMA rate of the winsorised |delta| (accepted samples only)
spread_floor: 1.0e-5     # normalised units
max_consecutive: 5       # after this many consecutive flags: a level change, not a peak
resync_samples: 200      # ... then accept that channel unscreened while the predictor catches up
warmup_samples: 300      # after a reset only NaN/inf are flagged (reservoir transient ~3 s)
flagged_variance: 1.0e4  # R entry of a flagged channel for that step
