# Settings of the live companion for PX4 v1.15 SITL with SIH (PX4's own quadrotor physics, airframe
# 10040), over PX4's onboard link with body-rate setpoints. Fly it with a scenario whose vehicle is
# vehicles/px4_sih_quad.yaml (scenarios px4_sih_hover, px4_sih_lemniscate):
#   companion run --config configs/companion_px4_sih.yaml --scenario px4_sih_lemniscate
# PX4 instance N: --target N+1:1 (MAV_SYS_ID = N + 1); for N <= 9 --connect udpin:0.0.0.0:<14540+N>;
# for N >= 10 PX4 sends to 14549 until a partner speaks: --connect udpin:0.0.0.0:PORT --greet 127.0.0.1:<14580+N>.
# Validated by companion.app.settings.CompanionConfig; the command line overrides the connection,
# target, output, clock and rate.
connect: udpin:0.0.0.0:14540    # PX4 SITL instance 0's onboard link
output: rates                   # SET_ATTITUDE_TARGET: stock PX4 >= 1.14 ignores SET_ACTUATOR_CONTROL_TARGET
clock: realtime                 # PX4 SITL's lockstep is with its own simulator, not with our setpoints
rate_hz: 100                    # control loop rate (the model's dt is 0.01 s: keep 100)
rt_priority: 0                  # > 0: ask for SCHED_FIFO at this priority (needs CAP_SYS_NICE; refused -> normal)
estimator: aekf                 # ekf | aekf
anomaly: esn                    # esn | lpf | none
sysid: 1                        # our system id (the autopilot's, as a companion on the same vehicle)
compid: 191                     # MAV_COMP_ID_ONBOARD_COMPUTER
target: {sysid: 1, compid: 1}   # the autopilot
heartbeat_timeout_s: 10.0
streams_timeout_s: 5.0
ready_timeout_s: 90.0           # PX4 SITL: ATTITUDE and system_status STANDBY about 35-40 s after boot
command_timeout_s: 0.5          # wait for COMMAND_ACK, then retry
command_retries: 4
# Telemetry we ask for (SET_MESSAGE_INTERVAL, Hz; 0 leaves the autopilot's default, -1 turns off)
streams_hz:
  ATTITUDE: 100
  LOCAL_POSITION_NED: 50
  # no HEARTBEAT: PX4 sends it at 1 Hz and answers SET_MESSAGE_INTERVAL for it with FAILED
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
  clock_rate_tolerance: 0.25    # SITL's lockstep clock ran at 0.88 of the wall on a loaded host (a real
                                # autopilot keeps the wall's pace: companion.yaml's 0.05)
thrust_curve:                   # SIH: each motor gives SIH_T_MAX c newtons (linear, THR_MDL_FAC 0), so the
  min_n: 0.0                    # normalised collective thrust of SET_ATTITUDE_TARGET is the mean motor
  max_n: 5.0                    # thrust over SIH_T_MAX (hover: 9.81 / 4 / 5 = 0.49; PX4's MPC_THR_HOVER 0.5)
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
  stale_s: 0.3                  # telemetry older than this: hold the last safe command (SITL's lockstep
                                # clock pauses ~0.1 s on a busy host: measured 105 ms)
  hold_s: 0.5                   # ... for this long, then command a landing (AUTO.LAND)
  link_lost_s: 1.0              # nothing at all received for this long: stop sending
  takeover_wait_s: 30.0         # after a pilot takeover, wait this long for disarm, then exit
  on_signal: land               # SIGINT/SIGTERM: land (AUTO.LAND) | hold (AUTO.LOITER, hand back)
  max_position_error_m: 5.0     # |estimate - measurement| beyond this: estimator diverged
  max_tilt_deg: 70.0
rates:
  lead: 6.0                     # 1 / (K dt): PX4 SIH tracks a rate setpoint as a first-order loop of
                                # K ~ 1 / 60 ms (MC_ROLLRATE_P 0.15 through its allocation: ~17 1/s)
  delay_ms: 80                  # PX4's rate loop + SIH motors (SIH_T_TAU 50 ms): measured rate-tracking lag 60-80 ms
  estimator: ekf                # the autopilot allocates: per-motor fault estimates are not trusted here
deadline:
  margin_ms: 3.0                # NMPC budget = period - time already used - margin
report:
  fault_hz: 5                   # NAMED_VALUE_FLOAT theta1..thetaN
  fault_threshold: 0.1          # STATUSTEXT when a motor's fault estimate crosses this
  anomaly_statustext_s: 1.0     # at most one anomaly STATUSTEXT per this many seconds
log:
  dir: out/companion
  flush_s: 0.2                  # signal log flushed this often (SIGKILL loses at most this much)
