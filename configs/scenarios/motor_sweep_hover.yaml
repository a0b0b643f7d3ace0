# Single-motor and paired-motor fault sweeps (companion experiment motor-sweep): hover at 2 m,
# 15 s, nominal sensor noise. The fault (from 5 s) is set per flight by the sweep; the schedule
# here is its shape (motor 1 at 0.3).
name: motor_sweep_hover
duration_s: 15
controller: default
reference: {type: hover, position_m: [0.0, 0.0, 2.0]}
initial: {position_m: [0.0, 0.0, 2.0]}
plant:
  sensor_noise: {angle_rad: 0.003, rate_radps: 0.01, position_m: 0.01}
actuator_faults:
  - {t_s: 5.0, theta: [0.3, 0.0, 0.0, 0.0, 0.0, 0.0]}
