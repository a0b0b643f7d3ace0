# Settings of the live companion for real PX4 v1.13.3 SITL built without lockstep (the build that
# honours SET_ACTUATOR_CONTROL_TARGET in OFFBOARD), airframe typhoon_h480 (Hexa X), with a six-motor
# pass-through mixer loaded over its hexa_x mixer, flying sim-bridge's rotor-level hexacopter
# (sim-bridge --px4-sim --px4-realtime): the paper's per-motor setpoints on the real firmware.
#   sim-bridge --px4-sim --px4-realtime --instance N --plant realistic --wind calm
#   PX4_FLAVOUR=nolockstep PX4_INSTANCE=N ../shared/px4/v1.13.3/run.sh hexa
#   px4-param --instance N set NAV_RCL_ACT 0; ... COM_RCL_EXCEPT 4; ... COM_DISARM_PRFLT -1   (no RC)
#   px4-param --instance N set EKF2_GPS_DELAY 10    (the simulator's GPS delay: 10 ms realistic, 0 matched)
#   px4-mixer --instance N load /dev/pwm_output0 pass6.main.mix     (the six-motor pass-through mixer of docs/px4.md)
#   companion run --config configs/companion_px4_hil_v113.yaml --scenario px4_hil_motors_lemniscate ...
# (benchmarks/px4_latency.py runs all of it and measures the latency.) EKF2_GPS_DELAY is what made
# it fly: at PX4's default 110 ms (a real receiver's) EKF2 fuses the simulator's GPS as 100 ms older
# than it is, its horizontal position runs 20-30 % larger than the truth, and the companion's
# position loop oscillated at about 0.5 Hz into the tilt failsafe (hover and lemniscate, both
# presets). The latency itself is small (docs/px4.md): a setpoint reaches the plant 0.2-0.4 ms after
# it is sent (medians; 95th percentile at most 2 ms), PX4's attitude is 14-17 ms old at its stamp
# (10 ms of it the plant's sensor delay) and 16-20 ms old when it arrives (position, less well
# fitted, about the same).
connect: udpin:0.0.0.0:14540    # PX4 SITL instance 0's onboard link
output: motors                  # SET_ACTUATOR_CONTROL_TARGET group 0 through the pass-through mixer
clock: realtime                 # PX4 v1.13.3 without lockstep: real time
rate_hz: 100
rt_priority: 0
estimator: ekf                  # healthy lemniscate 0.24 m on the truth; aekf (fault estimates, needs the
                                # scenario's plant: realistic for its first-second hold) 0.24-0.37 m in 4 of
                                # 6 flights (two flipped before the loss), the 30 % loss survived 1 of 4;
                                # with ekf 0 of 2, on sim-bridge in lockstep 0 of 1 each (docs/px4.md)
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
  estimator: ekf                # PX4 allocates: per-motor fault estimates are not used here
motors:
  delay_ms: 0.0                 # measured: the setpoint reaches the plant 2-3 ms after the step's clock
                                # (the step's solve 1.2-2.2 ms + PX4's receiver, mixer and output 0.2-0.4 ms,
                                # medians), a quarter of a control step, which the estimate's 10 ms grid
                                # rounds away. The telemetry's 14-17 ms is the estimator's measurement delay
                                # (scenario plant: realistic, one step) and the 30 ms motor lag its
                                # motor_time_constant_s. 35 ms here (the motor lag as a dead time): 0.246 m
                                # on the lemniscate against 0.235-0.238 m with 0 (docs/px4.md)
deadline:
  margin_ms: 3.0
report:
  fault_hz: 5
  fault_threshold: 0.1
  anomaly_statustext_s: 1.0
log:
  dir: out/companion
  flush_s: 0.2
