# Settings of the live companion (`companion run`), validated by companion.app.settings.CompanionConfig.
# The command line overrides the connection, output, clock and rate; everything else lives here.
connect: udpin:0.0.0.0:14540    # pymavlink connection string (PX4 SITL's onboard link)
output: motors                  # motors: SET_ACTUATOR_CONTROL_TARGET | rates: SET_ATTITUDE_TARGET
clock: auto                     # lockstep | realtime | auto (lockstep when the autopilot is sim-bridge in lockstep)
rate_hz: 100                    # control loop rate (the model's dt is 0.01 s: keep 100)
rt_priority: 0                  # > 0: ask for SCHED_FIFO at this priority (needs CAP_SYS_NICE; refused -> normal)
busy_wait: false                # true: poll the link between steps without sleeping (a whole core)
busy_wait_rest_ms: null         # busy_wait: sleep this long after each step first (null: 0, or a tenth of the period with rt_priority)
estimator: aekf                 # ekf | aekf
anomaly: esn                    # esn | lpf | none
sysid: 1                        # our system id (the autopilot's, as a companion on the same vehicle)
compid: 191                     # MAV_COMP_ID_ONBOARD_COMPUTER
target: {sysid: 1, compid: 1}   # the autopilot
heartbeat_timeout_s: 10.0
streams_timeout_s: 5.0
command_timeout_s: 0.5          # wait for COMMAND_ACK, then retry
command_retries: 4
# Telemetry we ask for (SET_MESSAGE_INTERVAL, Hz; 0 leaves the autopilot's default, -1 turns off)
streams_hz:
  ATTITUDE: 100
  LOCAL_POSITION_NED: 50
  HEARTBEAT: 10                 # mode changes seen within 0.1 s (PX4 sends 1 Hz by default)
  EXTENDED_SYS_STATE: 5
  SYS_STATUS: 5
  ATTITUDE_QUATERNION: -1       # not used: save bandwidth and parsing
  HIGHRES_IMU: -1
  GLOBAL_POSITION_INT: -1
  ODOMETRY: -1
  ALTITUDE: -1
stream_min_fraction: 0.5        # a requested stream must arrive at >= this fraction of its rate
streams_check_s: 0.5            # the rates counted this long once each stream arrives (a slow one is reported)
telemetry:
  clock_rate_tolerance: 0.05    # the autopilot clock's rate may be this far from the wall's (real time);
                                # a growing link delay beyond it is not taken for a slow clock
thrust_curve:                   # PX4's THR_MDL_FAC model: F = min + (max - min) ((1-k) c + k c^2)
  min_n: 0.0
  max_n: 8.0
  k: 0.0
sequence:
  prestream_s: 0.5              # idle setpoints before OFFBOARD (PX4 wants a live stream)
  idle_control: 0.0             # motor command while streaming on the ground
  takeoff_speed_mps: 0.5
  takeoff_min_s: 2.0
  settle_s: 2.0                 # hover at the reference's start before the mission clock runs
  land_speed_mps: 0.5
  land_below_m: 0.15            # the landing reference ends this far below the ground
  landed_z_m: 0.06
  landed_hold_s: 0.5
  duration_s: null              # fly this much of the scenario (null: its duration_s)
failsafe:
  stale_s: 0.1                  # telemetry older than this: hold the last safe command
  hold_s: 0.5                   # ... for this long, then command a landing (AUTO.LAND)
  link_lost_s: 1.0              # nothing at all received for this long: stop sending
  takeover_wait_s: 30.0         # after a pilot takeover, wait this long for disarm, then exit
  on_signal: land               # SIGINT/SIGTERM: land (AUTO.LAND) | hold (AUTO.LOITER, hand back)
  max_position_error_m: 5.0     # |estimate - measurement| beyond this: estimator diverged
  max_tilt_deg: 70.0
rates:
  lead: 5.0                     # --output rates: 1 / (autopilot rate-loop gain x dt); sim-bridge MC_RATE_K 20 -> 5
  estimator: ekf                # the autopilot allocates: per-motor fault estimates are not trusted here
motors:
  delay_ms: 0.0                 # --output motors: the setpoint reaches the motors this much after it is sent (plan for then)
deadline:
  margin_ms: 3.0                # NMPC budget = period - time already used - margin
report:
  fault_hz: 5                   # NAMED_VALUE_FLOAT theta1..thetaN
  fault_threshold: 0.1          # STATUSTEXT when a motor's fault estimate crosses this
  anomaly_statustext_s: 1.0     # at most one anomaly STATUSTEXT per this many seconds
log:
  dir: out/companion
  flush_s: 0.2                  # signal log flushed this often (SIGKILL loses at most this much)
