# A 1.5 kg quad X (PX4 airframe 4001 motor order and spin) built from the same rotors as hexa_x:
# the geometry-generic check and the rotorpy comparison (rotorpy's Multirotor has four rotors).
name: quad_x
mass_kg: 1.5
gravity_mps2: 9.81
arm_length_m: 0.25
inertia: {jxx_kgm2: 0.0217, jyy_kgm2: 0.0217, jzz_kgm2: 0.040}
rotor:
  thrust_coefficient_n_per_radps2: 8.0e-6
  torque_coefficient_nm_per_radps2: 8.0e-8
  speed_min_radps: 0.0
  speed_max_radps: 1000.0
  time_constant_s: 0.03
  drag_coefficient_n_per_radps_mps: 8.06428e-5
esc: {thrust_model_factor: 0.0}
rotors:
  - {x: 0.7071,  y: 0.7071,  spin: ccw}   # 1 front-right
  - {x: -0.7071, y: -0.7071, spin: ccw}   # 2 rear-left
  - {x: 0.7071,  y: -0.7071, spin: cw}    # 3 front-left
  - {x: -0.7071, y: 0.7071,  spin: cw}    # 4 rear-right
body_drag:
  quadratic_n_per_mps2: [0.0245, 0.0245, 0.049]
