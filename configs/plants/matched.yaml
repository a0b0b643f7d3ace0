# What the controller believes, flown: the paper's vehicle at rotor level with no motor lag, no
# drag, no wind, no mismatch, perfect sensors. For the paper's figures and for holding the plant
# against the controller's model.
name: matched
vehicle: hexa_x_paper.yaml
fault_kind: thrust_coefficient
substeps: 4
ground_friction: 0.5
