# A hover at 1.5 m for the live companion, 20 s, nominal sensor noise. No fault in the schedule:
# the test stops a rotor with MAV_CMD_INJECT_FAILURE (motor off) from the ground-station link, as
# an operator would on a bench; the companion declares it lost, holds and lands.
name: app_rotor_loss
duration_s: 20
seed: 5
reference: {type: hover, position_m: [0.0, 0.0, 1.5]}
plant:
  sensor_noise: {angle_rad: 0.003, rate_radps: 0.01, position_m: 0.01}
