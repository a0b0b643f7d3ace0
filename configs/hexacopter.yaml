# Hexacopter of the paper's Table I, with PX4's Hexa X geometry (airframe 6001).
# Rotor positions: PX4 body frame (x forward, y right), normalised by arm_length_m.
# Spin: as PX4 lists it (CCW rotors carry positive KM).
name: hexa_x
mass_kg: 1.5
arm_length_m: 0.268
inertia:
  jxx_kgm2: 0.027465
  jyy_kgm2: 0.027465
  jzz_kgm2: 0.053868
drag_coefficient_m: 0.01     # b: yaw moment [N m] per newton of rotor thrust
gravity_mps2: 9.81
dt_s: 0.01
thrust_min_n: 0.0
thrust_max_n: 8.0
rotors:
  - {x: 0.0,    y: 1.0,  spin: cw}    # 1 right
  - {x: 0.0,    y: -1.0, spin: ccw}   # 2 left
  - {x: 0.866,  y: -0.5, spin: cw}    # 3 front-left
  - {x: -0.866, y: 0.5,  spin: ccw}   # 4 rear-right
  - {x: 0.866,  y: 0.5,  spin: ccw}   # 5 front-right
  - {x: -0.866, y: -0.5, spin: cw}    # 6 rear-left
