name: hover
duration_s: 10
reference: {type: hover, position_m: [0.0, 0.0, 2.0]}
initial: {position_m: [0.0, 0.0, 1.0]}
