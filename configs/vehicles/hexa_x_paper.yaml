# The paper's hexacopter (Table I: m, L, J, b) at rotor level, exactly as the controller believes
# it: no motor lag, no drag, no battery, no mismatch. PX4 Hexa X geometry (airframe 6001), motor
# order and spin as PX4 lists them (see configs/hexacopter.yaml).
#
# Rotor coefficients: k_T = 8e-6 N/(rad/s)^2 with w_max = 1000 rad/s gives k_T w_max^2 = 8 N, the
# paper's thrust bound; k_T is within 7 % of the RotorS AscTec Firefly model's motor constant
# (8.54858e-6, a 1.5 kg hexacopter; Furrer et al., "RotorS - A Modular Gazebo MAV Simulator
# Framework", 2016). k_Q = b k_T with b = 0.01 m (Table I). With the ESC map's thrust-model factor
# 0 the thrust is exactly linear in the command: F = 8 N * c.
name: hexa_x_paper
mass_kg: 1.5
gravity_mps2: 9.81
arm_length_m: 0.268
inertia: {jxx_kgm2: 0.027465, jyy_kgm2: 0.027465, jzz_kgm2: 0.053868}
rotor:
  thrust_coefficient_n_per_radps2: 8.0e-6
  torque_coefficient_nm_per_radps2: 8.0e-8
  speed_min_radps: 0.0
  speed_max_radps: 1000.0
  time_constant_s: 0.0
esc: {thrust_model_factor: 0.0}
rotors:
  - {x: 0.0,    y: 1.0,  spin: cw}    # 1 right
  - {x: 0.0,    y: -1.0, spin: ccw}   # 2 left
  - {x: 0.866,  y: -0.5, spin: cw}    # 3 front-left
  - {x: -0.866, y: 0.5,  spin: ccw}   # 4 rear-right
  - {x: 0.866,  y: 0.5,  spin: ccw}   # 5 front-right
  - {x: -0.866, y: -0.5, spin: cw}    # 6 rear-left
