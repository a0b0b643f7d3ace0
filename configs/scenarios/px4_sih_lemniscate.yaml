# The paper's lemniscate (eq. 12-13, climbing 0.1 m/s) flown on PX4 SIH's quadrotor over
# --output rates (PX4's rate loop and allocation underneath the NMPC).
name: px4_sih_lemniscate
duration_s: 25
seed: 0
vehicle: vehicles/px4_sih_quad.yaml
controller: default
reference: {type: lemniscate, amplitude_m: 5.0, omega_radps: 0.3333333333333333, z0_m: 1.0, climb_mps: 0.1}
