# Experiment sensor-faults (beyond the paper): the eq. (15) asymmetric actuator faults of asymmetric.yaml
# (100 s lemniscate, sensor noise at the estimator's nominal R) plus measurement spikes of
# beta * sigma (paper eq. 17) on six channels from 5 s on (after the detector's 3 s warm-up).
# sigma: about the channel's standard deviation on this flight (angles 0.08 rad, rates 0.2 rad/s)
# and 0.5 m for positions; beta = 2. Periods differ per channel (20..45 samples).
name: sensor_faults
duration_s: 100
controller: default
reference: {type: lemniscate}
plant:
  sensor_noise: {angle_rad: 0.003, rate_radps: 0.01, position_m: 0.01}
actuator_faults:
  - {t_s: 10.0, theta: [0.10, 0.05, 0.20, 0.15, 0.10, 0.07]}
  - {t_s: 40.0, theta: [0.15, 0.10, 0.10, 0.05, 0.12, 0.15]}
  - {t_s: 70.0, theta: [0.12, 0.20, 0.15, 0.12, 0.20, 0.05]}
sensor_faults:
  - {channel: phi,    kind: spike, t_start_s: 5.0, period_samples: 20, beta: 2.0, sigma: 0.08}
  - {channel: phid,   kind: spike, t_start_s: 5.0, period_samples: 25, beta: 2.0, sigma: 0.2}
  - {channel: theta,  kind: spike, t_start_s: 5.0, period_samples: 30, beta: 2.0, sigma: 0.08}
  - {channel: thetad, kind: spike, t_start_s: 5.0, period_samples: 35, beta: 2.0, sigma: 0.2}
  - {channel: y,      kind: spike, t_start_s: 5.0, period_samples: 40, beta: 2.0, sigma: 0.5}
  - {channel: z,      kind: spike, t_start_s: 5.0, period_samples: 45, beta: 2.0, sigma: 0.5}
