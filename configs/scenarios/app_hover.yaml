# A hover at 1 m for the live-companion failsafe tests.
name: app_hover
duration_s: 30
reference: {type: hover, position_m: [0.0, 0.0, 1.0]}
