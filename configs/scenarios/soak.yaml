# Soak flight (benchmarks/soak.py): one hour of the paper's lemniscate at constant height (climb 0;
# the paper's 0.1 m/s climb would end 360 m up), with sensor noise on, so the AEKF runs a real
# filter for the whole hour. A mild motor-1 fault from the half hour on makes the fault estimate
# and its covariance S move during the soak rather than sit at the prior.
name: soak
duration_s: 3600
seed: 7
controller: default
reference: {type: lemniscate, amplitude_m: 5.0, omega_radps: 0.3333333333333333, z0_m: 2.0, climb_mps: 0.0}
initial: {position_m: [0.0, 0.0, 2.0]}
plant:
  substeps: 4
  sensor_noise: {angle_rad: 0.002, rate_radps: 0.005, position_m: 0.01}
actuator_faults:
  - {t_s: 1800, theta: [0.2, 0.0, 0.0, 0.0, 0.0, 0.0]}
