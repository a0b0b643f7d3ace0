# The companion's belief of the realistic plant's hexacopter (configs/vehicles/hexa_x.yaml) when it
# flies it through real PX4 (sim-bridge --px4-sim, scenarios px4_hil_*). Two numbers are what a
# builder measures before a first flight and are given to the controller: the mass on a scale
# (1.65 kg) and the motor thrust on a thrust stand (7.6 N at full command, linear: PX4's
# THR_MDL_FAC 0 and the plant's ESC map k 0). Everything else is the paper's Table I vehicle and
# stays unknown to the controller: the -10 % Jzz, the 30 ms motor lag, rotor and body drag, the
# 3 m/s wind with turbulence, sensor bias and delay.
# Rotor order and spin: PX4's Hexa X (airframe 6011), read from the running firmware with
#   px4-param --instance N show 'CA_ROTOR*'
# CA_ROTOR0..5 (PX, PY) = (0, 1) (0, -1) (0.866, -0.5) (-0.866, 0.5) (0.866, 0.5) (-0.866, -0.5),
# KM -0.05 (CW), +0.05 (CCW), -, +, +, -: the same order as configs/hexacopter.yaml.
name: px4_hil_hexa_x
mass_kg: 1.65
arm_length_m: 0.268
inertia:
  jxx_kgm2: 0.027465
  jyy_kgm2: 0.027465
  jzz_kgm2: 0.053868
drag_coefficient_m: 0.01
gravity_mps2: 9.81
dt_s: 0.01
thrust_min_n: 0.0
thrust_max_n: 7.6
rotors:
  - {x: 0.0,    y: 1.0,  spin: cw}    # 1 right
  - {x: 0.0,    y: -1.0, spin: ccw}   # 2 left
  - {x: 0.866,  y: -0.5, spin: cw}    # 3 front-left
  - {x: -0.866, y: 0.5,  spin: ccw}   # 4 rear-right
  - {x: 0.866,  y: 0.5,  spin: ccw}   # 5 front-right
  - {x: -0.866, y: -0.5, spin: cw}    # 6 rear-left
