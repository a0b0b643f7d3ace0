# Settings of the live companion for real PX4 v1.15 SITL (airframe 6011, PX4 Hexa X, EKF2) flying
# sim-bridge's rotor-level hexacopter plant (sim-bridge --px4-sim, lockstep at real-time speed),
# over PX4's onboard link with body-rate setpoints. Fly it with a scenario whose vehicle is the
# controller's belief of the plant (scenarios px4_hil_*: vehicles/px4_hil_hexa.yaml):
#   sim-bridge --px4-sim --instance N --plant realistic --scenario px4_hil_lemniscate
#   PX4_INSTANCE=N ../shared/px4/v1.15.4/run.sh hexa
#   companion run --config configs/companion_px4_hil.yaml --scenario px4_hil_lemniscate \
#       --target N+1:1 --connect udpin:0.0.0.0:PORT --greet 127.0.0.1:<14580+N>
# (for N <= 9: --connect udpin:0.0.0.0:<14540+N> and no --greet). docs/sim_bridge.md.
connect: udpin:0.0.0.0:14540    # PX4 SITL instance 0's onboard link
output: rates                   # SET_ATTITUDE_TARGET: stock PX4 >= 1.14 ignores SET_ACTUATOR_CONTROL_TARGET
clock: realtime                 # PX4's lockstep is with sim-bridge --px4-sim, paced at real time
rate_hz: 100
rt_priority: 0
estimator: aekf
anomaly: none                   # the companion sees EKF2's estimates, not raw sensors (PX4 screens those);
                                # the ESN flagged the roll-rate jump of the motor-loss onset as a sensor
                                # anomaly, the estimator then coasted on the model and the tilt failsafe fired
sysid: 1
compid: 191
target: {sysid: 1, compid: 1}
heartbeat_timeout_s: 10.0
streams_timeout_s: 5.0
ready_timeout_s: 90.0
command_timeout_s: 0.5
command_retries: 4
streams_hz:
  ATTITUDE: 100
  LOCAL_POSITION_NED: 50
  # no HEARTBEAT: PX4 answers SET_MESSAGE_INTERVAL for it with FAILED
  EXTENDED_SYS_STATE: 5
  SYS_STATUS: 5
  ATTITUDE_QUATERNION: -1
  HIGHRES_IMU: -1
  GLOBAL_POSITION_INT: -1
  ODOMETRY: -1
  ALTITUDE: -1
stream_min_fraction: 0.5
streams_check_s: 0.5            # the rates counted this long once each stream arrives (a slow one is reported)
telemetry:
  clock_rate_tolerance: 0.25    # PX4's lockstep clock (with sim-bridge --px4-sim) falls behind the wall
                                # on a loaded host, like SIH's (0.88 measured)
thrust_curve:                   # the measured motor thrust (vehicles/px4_hil_hexa.yaml: 7.6 N at full command,
  min_n: 0.0                    # linear: THR_MDL_FAC 0 on PX4 and the plant's ESC map k 0), so the
  max_n: 7.6                    # normalised collective thrust is the mean motor thrust over 7.6 N
  k: 0.0
sequence:
  prestream_s: 0.5
  idle_control: 0.0
  takeoff_speed_mps: 0.5
  takeoff_min_s: 2.0
  settle_s: 2.0
  land_speed_mps: 0.5
  land_below_m: 0.15
  landed_z_m: 0.06
  landed_hold_s: 0.5
  duration_s: null
failsafe:
  stale_s: 0.3
  hold_s: 0.5
  link_lost_s: 1.0
  takeover_wait_s: 30.0
  on_signal: land
  max_position_error_m: 5.0
  max_tilt_deg: 70.0
rates:
  lead: 10.0                    # 1 / (K dt): the Hexa X airframe's rate loop (MC_ROLLRATE_P 0.08) on this plant
                                # is slower than SIH's (K ~ 10 1/s); lead 6 (SIH's) and 3 flipped the
                                # vehicle, 10 and 12 flew (rates.delay_ms 80 and 100)
  delay_ms: 80                  # PX4's rate loop + the plant's 30 ms motor lag (120 flew too)
  estimator: aekf               # PX4 allocates: no per-motor fault estimates (held at 0), but with the scenario's
                                # rotor-level plant the adaptive law estimates the external force (offset-free):
                                # in the preset's 3 m/s wind the lemniscate went from 0.62-0.78 m (EKF) to 0.26 m
deadline:
  margin_ms: 3.0
report:
  fault_hz: 5
  fault_threshold: 0.1
  anomaly_statustext_s: 1.0
log:
  dir: out/companion
  flush_s: 0.2
