# PX4 SIH's quadrotor X (airframe 10040 sihsim_quadx, PX4 v1.15.4), from the running firmware's
# parameters:
#   px4-param --instance N show 'SIH_*'      (in the firmware's bin/, with its PX4_INSTANCE N)
# SIH_MASS 1.0, SIH_IXX 0.025, SIH_IYY 0.025, SIH_IZZ 0.030 (SIH_IXY/IXZ/IYZ 0), SIH_L_ROLL 0.2,
# SIH_L_PITCH 0.2, SIH_T_MAX 5.0 (N per motor at full command, linear in the command: THR_MDL_FAC 0),
# SIH_Q_MAX 0.1 (N m per motor at full command), SIH_KDV 1.0 (linear drag, N per m/s, in the local
# frame: linear_drag_n_per_mps); not in this model: SIH_T_TAU 0.05 s (motor lag: with --output rates
# it is part of the autopilot's rate loop, rates.delay_ms) and SIH_KDW 0.025 (angular drag).
# Rotor order is PX4's motor order for the quad X (CA_ROTOR0..3): 1 front-right CCW, 2 rear-left
# CCW, 3 front-left CW, 4 rear-right CW. Positions: PX4 body frame (x forward, y right) divided by
# arm_length_m = SIH_L_PITCH = SIH_L_ROLL (each rotor 0.2 m forward/aft and 0.2 m right/left).
# Spin: as PX4 lists it (CCW rotors carry positive CA_ROTORi_KM).
name: px4_sih_quad_x
mass_kg: 1.0
arm_length_m: 0.2
inertia:
  jxx_kgm2: 0.025
  jyy_kgm2: 0.025
  jzz_kgm2: 0.030
drag_coefficient_m: 0.02     # b = SIH_Q_MAX / SIH_T_MAX: yaw moment [N m] per newton of thrust
linear_drag_n_per_mps: 1.0   # SIH_KDV: 1 N against 1 m/s (2 m/s on the lemniscate: a 0.2 rad tilt)
gravity_mps2: 9.81
dt_s: 0.01
thrust_min_n: 0.0
thrust_max_n: 5.0            # SIH_T_MAX
rotors:
  - {x: 1.0,  y: 1.0,  spin: ccw}   # 1 front-right
  - {x: -1.0, y: -1.0, spin: ccw}   # 2 rear-left
  - {x: 1.0,  y: -1.0, spin: cw}    # 3 front-left
  - {x: -1.0, y: 1.0,  spin: cw}    # 4 rear-right
