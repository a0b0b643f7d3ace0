# Defaults of the bundled MAVLink simulator (sim-bridge); the command line overrides them.
clock: lockstep            # lockstep | realtime
dt_s: 0.01                 # physics step [s]
lockstep_fallback_s: 0.05  # no setpoint for this long (wall) -> advance on the wall clock
vehicle: hexacopter.yaml
scenario: null             # e.g. sim_motor_fault.yaml (actuator and sensor faults)
onboard:                   # PX4 SITL's onboard link: binds 14580, sends to 14540
  url: udpout:127.0.0.1:14540
  bind_port: 14580
gcs:                       # ground-station link ("normal" stream profile)
  url: udpout:127.0.0.1:14550
  bind_port: 18570
  profile: normal
params:
  COM_OF_LOSS_T: 1.0
  COM_OBL_RC_ACT: 0        # PX4's default: Position (without RC: descends and lands); 4 = Land
stream_rates_hz: {}        # e.g. {ATTITUDE: 250}
home: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
security:                  # MAVLink 2 signing + sender allowlist (docs/reliability.md)
  signing_key_file: null   # key file (64 hex digits, chmod 600) -- never the key itself here
  signing_key_env: null    # or: name of an environment variable holding the key
  allow: []                # e.g. ["255:190", "254:*"]; empty = every sender
