# Experiment III-A (Fig. 3): lemniscate, 25 s, symmetric fault on all motors injected at 5 s.
# The fault level is set per flight by the sweep; the schedule here is its shape (level 0.1).
name: fault_sweep
duration_s: 25
controller: default
reference: {type: lemniscate}
plant:
  sensor_noise: {angle_rad: 0.003, rate_radps: 0.01, position_m: 0.01}
actuator_faults:
  - {t_s: 5.0, theta: [0.1, 0.1, 0.1, 0.1, 0.1, 0.1]}
