# A hover at 1.5 m for the live companion: motor 1 loses 30 % of its thrust 3 s into the mission
# (scenario time counts from the simulator's first step), nominal sensor noise. The companion
# isolates it and keeps hovering; the isolation reaches the ground station as a STATUSTEXT.
name: app_motor_fault
duration_s: 10
seed: 4
reference: {type: hover, position_m: [0.0, 0.0, 1.5]}
plant:
  sensor_noise: {angle_rad: 0.003, rate_radps: 0.01, position_m: 0.01}
actuator_faults:
  - {t_s: 9.0, theta: [0.3, 0.0, 0.0, 0.0, 0.0, 0.0]}
