# A hover at 1.5 m with PX4 SIH's quadrotor (the companion's model of the firmware's own physics).
name: px4_sih_hover
duration_s: 10
vehicle: vehicles/px4_sih_quad.yaml
controller: default
reference: {type: hover, position_m: [0.0, 0.0, 1.5]}
