# The quadrotor of the pyulog sample log (autopilot AUAV-X2.1, SYS_AUTOSTART 10020, MAV_TYPE 2),
# for the open-loop estimator run of `companion experiment esn-real --estimator`.
# The log carries no airframe geometry, mass, inertia or thrust figure (PX4 keeps them in the
# airframe script and the mixer, not in parameters). Every number below marked ASSUMED is ours;
# the thrust curve (companion/experiments/aekf_real.py) takes PWM_MIN, PWM_MAX and MPC_THR_HOVER
# from the log itself.
# Rotor positions: PX4's Quad X order (motor 1 front-right CCW, 2 rear-left CCW, 3 front-left CW,
# 4 rear-right CW), FRD body frame (x forward, y right), normalised by arm_length_m. ASSUMED: the
# 100xx airframes of PX4 are quadrotors with the Quad X (or a near-X "wide") mixer; the log does
# not say which.
name: auav_x21_quad
mass_kg: 1.0                 # ASSUMED: a 450-class quadrotor with a 3S battery (BAT_N_CELLS 3 in the log)
arm_length_m: 0.225          # ASSUMED: 450 mm motor-to-motor diagonal
inertia:                     # ASSUMED: scaled from the Table I hexacopter by m l^2
  jxx_kgm2: 0.0095
  jyy_kgm2: 0.0095
  jzz_kgm2: 0.0186
drag_coefficient_m: 0.016    # ASSUMED: yaw moment per newton of thrust, typical of 10" propellers
gravity_mps2: 9.81
dt_s: 0.01
thrust_min_n: 0.0
thrust_max_n: 4.905          # from the log's MPC_THR_HOVER = 0.5 with the ASSUMED mass: m g / (4 x 0.5), linear curve
rotors:
  - {x: 0.7071,  y: 0.7071,  spin: ccw}   # 1 front-right
  - {x: -0.7071, y: -0.7071, spin: ccw}   # 2 rear-left
  - {x: 0.7071,  y: -0.7071, spin: cw}    # 3 front-left
  - {x: -0.7071, y: 0.7071,  spin: cw}    # 4 rear-right
