# The paper's lemniscate (eq. 12-13, climbing 0.1 m/s) flown by the companion over real PX4
# (--output rates) on sim-bridge's rotor-level hexacopter (sim-bridge --px4-sim). The companion
# reads the reference and its vehicle (vehicles/px4_hil_hexa.yaml: the weighed mass and measured
# thrust, the rest the paper's Table I hexacopter);
# sim-bridge --px4-sim reads the fault schedule, its times counted from PX4's first arming (arming,
# takeoff and the settle hover take about 5 s, so 12 s is some 7 s into the lemniscate).
name: px4_hil_lemniscate
duration_s: 25
seed: 0
vehicle: vehicles/px4_hil_hexa.yaml
controller: default
# what the companion believes of the vehicle under PX4: the rotor-level plant's latency (its sensors'
# 10 ms, the 30 ms motor lag) and the offset-free estimator (the wind's force and the model error
# estimated as an external acceleration); sim-bridge --plant gives the plant that flies
plant: {preset: realistic}
reference: {type: lemniscate, amplitude_m: 5.0, omega_radps: 0.3333333333333333, z0_m: 1.0, climb_mps: 0.1}
actuator_faults:
  - {t_s: 12.0, theta: [0.3, 0.0, 0.0, 0.0, 0.0, 0.0]}
