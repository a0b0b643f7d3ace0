# For the simulator (sim-bridge --scenario sim_faults.yaml): a motor loses 30 % at 2 s, and the
# roll measurement gets a spike of beta*sigma every 10 samples, a yaw bias from 1 s and an x dropout
# between 3 s and 3.5 s (LOCAL_POSITION_NED is not sent while it lasts).
name: sim_faults
duration_s: 10
seed: 3
reference: {type: hover, position_m: [0.0, 0.0, 1.0]}
plant:
  substeps: 4
  sensor_noise: {angle_rad: 0.001, rate_radps: 0.002, position_m: 0.01}
actuator_faults:
  - {t_s: 2.0, theta: [0.3, 0.0, 0.0, 0.0, 0.0, 0.0]}
sensor_faults:
  - {channel: phi, kind: spike, t_start_s: 0.5, period_samples: 10, beta: 5.0, sigma: 0.1}
  - {channel: psi, kind: bias, t_start_s: 1.0, value: 0.2}
  - {channel: x, kind: dropout, t_start_s: 3.0, t_end_s: 3.5}
