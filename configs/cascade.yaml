# PX4-style cascaded controller (companion.core.cascade): the baseline for the NMPC.
# Keys are PX4 parameter names, lower-cased. Values start from PX4's defaults; every change from
# them, and why, is in docs/baseline.md.
position:                      # mc_pos_control
  mpc_xy_p: 0.95               # 1/s: m/s of velocity setpoint per m of horizontal position error
  mpc_z_p: 1.0                 # 1/s
  mpc_xy_vel_p_acc: 1.8        # m/s^2 per m/s of horizontal velocity error
  mpc_xy_vel_i_acc: 0.4        # m/s^2 per m of integrated velocity error
  mpc_xy_vel_d_acc: 0.2        # m/s^2 per m/s^2 of (filtered) acceleration
  mpc_z_vel_p_acc: 4.0
  mpc_z_vel_i_acc: 2.0
  mpc_z_vel_d_acc: 0.0
  mpc_xy_vel_max_mps: 12.0
  mpc_z_vel_max_up_mps: 3.0
  mpc_z_vel_max_dn_mps: 1.5
  mpc_tiltmax_air_deg: 45.0
  mpc_thr_min: 0.12            # collective limits, fractions of n u_max
  mpc_thr_max: 1.0
  mpc_veld_lp_hz: 5.0          # low-pass of the velocity derivative (D term)
  feedforward: true            # the trajectory's velocity and acceleration, as PX4 takes them in offboard
attitude:                      # mc_att_control: rad/s of rate setpoint per rad of error
  mc_roll_p: 10.0              # PX4 default 6.5; raised as PX4 tuning does, while a 10 deg step stays free of overshoot
  mc_pitch_p: 10.0             # PX4 default 6.5
  mc_yaw_p: 2.8
  mc_rollrate_max_degps: 220.0
  mc_pitchrate_max_degps: 220.0
  mc_yawrate_max_degps: 200.0
rate:                          # mc_rate_control: normalised torque (1 = full authority about the axis)
  mc_rollrate_p: 0.3           # per rad/s of rate error; PX4 default 0.15, oscillates at 1.0 here
  mc_rollrate_i: 0.2           # per rad of integrated rate error
  mc_rollrate_d: 0.003         # per rad/s^2 of (filtered) angular acceleration
  mc_pitchrate_p: 0.3          # PX4 default 0.15
  mc_pitchrate_i: 0.2
  mc_pitchrate_d: 0.003
  mc_yawrate_p: 1.0            # PX4 default 0.2 (x MC_YAWRATE_K 5, PX4's largest): the weak yaw
                               # authority (b = 0.01 m) made yaw overshoot 57 % with the default
  mc_yawrate_i: 0.5            # PX4 default 0.1 (x 5, as P)
  mc_yawrate_d: 0.0
  mc_rr_int_lim: 0.3           # integrator limits, normalised torque
  mc_pr_int_lim: 0.3
  mc_yr_int_lim: 0.3
  dterm_cutoff_hz: 30.0        # low-pass of the rate derivative (PX4's IMU_DGYRO_CUTOFF)
  mc_yaw_tq_cutoff_hz: 2.0     # low-pass of the yaw torque setpoint (PX4's MC_YAW_TQ_CUTOFF); 0: off
allocation:
  yaw_headroom: 0.15           # PX4: yaw may use 15 % of the range above u_max before it is cut
