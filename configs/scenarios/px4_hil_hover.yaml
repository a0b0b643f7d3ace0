# A hover at 1 m on sim-bridge's rotor-level hexacopter under real PX4 (sim-bridge --px4-sim), the
# companion's vehicle its belief of the realistic plant (vehicles/px4_hil_hexa.yaml). Used for the
# per-motor flight on PX4 v1.13.3 without lockstep (--output motors through a pass-through mixer).
name: px4_hil_hover
duration_s: 10
seed: 0
vehicle: vehicles/px4_hil_hexa.yaml
controller: default
reference: {type: hover, position_m: [0.0, 0.0, 1.0]}
