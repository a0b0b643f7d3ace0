# A square at 3 m, with a yaw turn at the end.
name: waypoints
duration_s: 30
reference:
  type: waypoints
  waypoints:
    - {t_s: 0,  position_m: [0, 0, 1]}
    - {t_s: 4,  position_m: [0, 0, 3]}
    - {t_s: 10, position_m: [4, 0, 3]}
    - {t_s: 16, position_m: [4, 4, 3]}
    - {t_s: 22, position_m: [0, 4, 3], yaw_rad: 0.0}
    - {t_s: 28, position_m: [0, 0, 3], yaw_rad: 1.0}
