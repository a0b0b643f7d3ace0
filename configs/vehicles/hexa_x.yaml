# A real 1.5 kg-class Hexa X as the controller does not quite know it. Every number is the
# truth; `mismatch` gives truth / belief, so the controller's model (controller_belief) is the
# paper's Table I vehicle (configs/vehicles/hexa_x_paper.yaml, configs/hexacopter.yaml).
#
# Sources:
#  [T1] Diget, Hasan, Manoonpong, "Fault-Tolerant Model Predictive Control for Multirotor UAVs",
#       Table I: m 1.5 kg, L 0.268 m, Jxx = Jyy 0.027465, Jzz 0.053868 kg m^2, b 0.01 m, 8 N max.
#  [R]  Furrer, Burri, Achtelik, Siegwart, "RotorS - A Modular Gazebo MAV Simulator Framework",
#       Robot Operating System (ROS), Springer 2016; its AscTec Firefly model (a 1.5 kg
#       hexacopter): motor constant 8.54858e-6 N s^2, rotor drag coefficient 8.06428e-5
#       N s/m per rad/s, motor time constants 12.5 ms up / 25 ms down.
#  [F]  Faessler, Franchi, Scaramuzza, "Differential Flatness of Quadrotor Dynamics Subject to
#       Rotor Drag for Accurate Tracking of High-Speed Trajectories", IEEE RA-L 2018: identified
#       mass-normalised rotor drag 0.2..0.5 1/s (cross-check of the drag magnitude below).
#  [S]  PX4 SIH simulator defaults: SIH_T_TAU 0.05 s motor time constant.
#  [H]  Hoerner, "Fluid-Dynamic Drag", 1965: bluff bodies C_D ~ 1.0.
name: hexa_x
mass_kg: 1.65             # [T1] 1.5 kg + 10 % (payload, wiring, a bigger battery): mismatch.mass
gravity_mps2: 9.81
arm_length_m: 0.268       # [T1]
inertia:
  jxx_kgm2: 0.027465      # [T1]
  jyy_kgm2: 0.027465      # [T1]
  jzz_kgm2: 0.0484812     # [T1] Jzz - 10 % (mass nearer the centre than modelled): mismatch.inertia_zz
rotor:
  # [T1] 8 N at 1000 rad/s believed (8e-6, within 7 % of [R]); the real propellers give 5 % less
  # (e.g. lower air density, slightly worn blades): k_T and k_Q both x 0.95, as density scales both.
  thrust_coefficient_n_per_radps2: 7.6e-6
  torque_coefficient_nm_per_radps2: 7.6e-8
  speed_min_radps: 0.0
  speed_max_radps: 1000.0
  # 30 ms: between [R]'s 12.5 / 25 ms and [S]'s 50 ms for 10-inch propellers
  time_constant_s: 0.03
  drag_coefficient_n_per_radps_mps: 8.06428e-5     # [R]; at hover 6 rotors give 0.17 1/s per kg, [F]'s order
  axial_drag_coefficient_n_per_radps_mps: 0.0
esc: {thrust_model_factor: 0.0}   # the autopilot's thrust curve is calibrated (PX4 THR_MDL_FAC)
rotors:
  - {x: 0.0,    y: 1.0,  spin: cw}    # 1 right
  - {x: 0.0,    y: -1.0, spin: ccw}   # 2 left
  - {x: 0.866,  y: -0.5, spin: cw}    # 3 front-left
  - {x: -0.866, y: 0.5,  spin: ccw}   # 4 rear-right
  - {x: 0.866,  y: 0.5,  spin: ccw}   # 5 front-right
  - {x: -0.866, y: -0.5, spin: cw}    # 6 rear-left
body_drag:
  # 0.5 rho C_D A with rho 1.225 kg/m^3, C_D 1.0 [H], frontal area 0.04 m^2 (centre plate,
  # battery, arms) and 0.08 m^2 seen from above (with the arms and motor mounts)
  linear_n_per_mps: [0.0, 0.0, 0.0]
  quadratic_n_per_mps2: [0.0245, 0.0245, 0.049]
battery:
  # 4S 5000 mAh LiPo, about 20 mOhm pack resistance; 70 % from battery to shaft (ESC x motor)
  cells: 4
  capacity_mah: 5000
  internal_resistance_ohm: 0.02
  v_full_per_cell: 4.2
  v_empty_per_cell: 3.5
  efficiency: 0.7
mismatch:
  mass: 1.10
  inertia_xx: 1.0
  inertia_yy: 1.0
  inertia_zz: 0.90
  arm: 1.0
  thrust_coefficient: 0.95
  torque_coefficient: 0.95
  motor_time_constant: 1.0
