# Hover at 1 m; from t = 6 s of simulator time the attitude and position channels drop out (the
# simulator stops sending ATTITUDE and LOCAL_POSITION_NED): the companion's stale-telemetry failsafe.
name: app_stale
duration_s: 30
reference: {type: hover, position_m: [0.0, 0.0, 1.0]}
sensor_faults:
  - {channel: phi, kind: dropout, t_start_s: 6.0}
  - {channel: x, kind: dropout, t_start_s: 6.0}
