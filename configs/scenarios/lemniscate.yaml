# The paper's reference (eq. 12-13): a Gerono lemniscate, climbing 0.1 m/s, 25 s, no faults.
name: lemniscate
duration_s: 25
seed: 0
controller: default
reference: {type: lemniscate, amplitude_m: 5.0, omega_radps: 0.3333333333333333, z0_m: 1.0, climb_mps: 0.1}
plant:
  substeps: 4
  sensor_noise: {angle_rad: 0.0, rate_radps: 0.0, position_m: 0.0}
