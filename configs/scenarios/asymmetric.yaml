# Paper eq. (15): three asymmetric actuator faults over 100 s of lemniscate (experiment III-B).
# Sensor noise at the estimator's nominal R (3 mrad, 10 mrad/s, 1 cm).
name: asymmetric
duration_s: 100
controller: default
reference: {type: lemniscate}
plant:
  sensor_noise: {angle_rad: 0.003, rate_radps: 0.01, position_m: 0.01}
actuator_faults:
  - {t_s: 10.0, theta: [0.10, 0.05, 0.20, 0.15, 0.10, 0.07]}
  - {t_s: 40.0, theta: [0.15, 0.10, 0.10, 0.05, 0.12, 0.15]}
  - {t_s: 70.0, theta: [0.12, 0.20, 0.15, 0.12, 0.20, 0.05]}
