# Hover at 2 m for 12 s on the realistic rotor-level plant (3 m/s mean wind with Dryden
# turbulence, +10 % mass, -5 % thrust coefficient, drag, 30 ms motor lag, sensor bias and 10 ms
# delay; configs/plants/realistic.yaml). The target is the mean position error after 2 s
# (summary key mean_error_after_2s_m).
name: hover_realistic
duration_s: 12
reference: {type: hover, position_m: [0.0, 0.0, 2.0]}
initial: {position_m: [0.0, 0.0, 2.0]}
plant: {preset: realistic}
