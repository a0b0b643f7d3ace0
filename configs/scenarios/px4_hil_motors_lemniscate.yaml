# The paper's lemniscate (eq. 12-13, climbing 0.1 m/s) flown by the companion with per-motor
# setpoints (--output motors) over real PX4 v1.13.3 without lockstep and its pass-through mixer, on
# sim-bridge's rotor-level hexacopter (sim-bridge --px4-sim --px4-realtime; docs/px4.md). The
# flight of px4_hil_lemniscate without its fault (the 30 % loss on motor 1 is not survived with
# per-motor setpoints on this plant, with or without PX4: docs/px4.md; give sim-bridge
# --scenario px4_hil_lemniscate to fly it). `plant: realistic` is the companion's belief of the
# vehicle's latency (configs/plants/realistic.yaml: the sensors' 10 ms delay, fused one control
# step late, and the 30 ms motor lag, in the estimator's model) and turns on the offset-free
# estimator (an external acceleration estimated, the fault estimates held for the first second).
name: px4_hil_motors_lemniscate
duration_s: 25
seed: 0
vehicle: vehicles/px4_hil_hexa.yaml
controller: default
plant: {preset: realistic}
reference: {type: lemniscate, amplitude_m: 5.0, omega_radps: 0.3333333333333333, z0_m: 1.0, climb_mps: 0.1}
