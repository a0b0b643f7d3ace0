# NMPC presets (paper eq. 7-10). The paper gives no weights and no rho: these are ours, tuned by
# the grid recorded in README.md ("NMPC tuning"). Units: q on [psi rad, x m, y m, z m] squared
# errors per predicted step, r on squared thrust changes per step [N^2], soft-constraint weights on
# the max-norm of softplus of the normalised constraints (c / bound - 1).
presets:
  # The paper's configuration as written: Np = 100, Nc = 1, reference held constant along the
  # horizon (eq. 7d), state soft constraint on the first predicted state only.
  paper:
    horizon_np: 100
    horizon_nc: 1
    q_tracking: [5.0, 10.0, 10.0, 10.0]  # q_psi 1 let yaw limit-cycle at +-1.3 rad (README)
    r_rate: 0.1
    rho: 50.0
    state_constraint: first
    reference_preview: false
  # Ours: the paper's horizons, with the state soft constraint over the whole horizon and the
  # reference sampled along the horizon (README: each deviation with its measured reason).
  default: &default
    horizon_np: 100
    horizon_nc: 1
    q_tracking: [5.0, 10.0, 10.0, 10.0]  # q_psi 1 let yaw limit-cycle at +-1.3 rad (README)
    r_rate: 0.1
    rho: 50.0
    state_constraint: horizon
    reference_preview: true
    # The rate terms from the NMPC's own move: referencing the excited command made the rate soft
    # constraint chase the multi-sine (0.5 N std chatter, motors 0.8 N apart along the
    # allocation's null space, with the true state in hover).
    rate_reference: move
    # Keep the motors at the minimum-norm fault-aware allocation of the wrench they make.
    w_allocation: 1.0
    # A rate bound a motor can follow: at the paper's 4 N/s the NMPC could not answer the roll
    # torque of one weak motor (it flipped at 0.3 on motor 1 even with the true state).
    du_max_n_per_s: 20.0
    # Once a rotor is lost, yaw is given up: its reference becomes the present yaw, so this weight
    # only asks the plan not to spin the vehicle up (the rotors left cannot hold yaw and roll or
    # pitch apart: docs/rotor_loss.md).
    q_psi_rotor_lost: 5.0
    # Fault identifiability: a 0.2 N multi-sine floor, 0.8 N for 4 s after the fault estimate
    # moves (README, "Beyond the paper"). In the first 3 s of a flight the estimator's own start
    # transient moves the estimate: the burst it triggers is the start-up's identification, and
    # ends at 3 s. Left to run its 4 s it shook the hover (0.13 rad roll std, matched plant) into
    # the 5th second, and the body rates at the moment an opposite pair stops set the yaw rate the
    # vehicle keeps after it (docs/rotor_loss.md); held off entirely, the realistic start lost it
    # (seed 1000 of Fig. 3 flipped at 0.65 s).
    # A burst also starts when the measured vertical velocity falls below the estimator's
    # prediction of it (where one is measured: the rotor-level plants, LOCAL_POSITION_NED live): a
    # stopped opposite pair can leave the fault estimate still while the disturbance takes its
    # thrust, and the pair test waits for the burst. The estimator fuses that velocity there, so a
    # drop shows in its prediction and not in its estimate: a one-sided CUSUM of the prediction's
    # excess in 0.05 m/s (the innovation's std on the realistic plant: 0.055), slack 2, threshold
    # 20. Realistic stopped pairs: it fired 0.17-0.23 s after the loss; healthy realistic hover and
    # lemniscates reached at most 2.8 in 120 s each, and it fired in none of 10 min of each
    # (docs/rotor_loss.md). (Against the estimate, before the velocity was fused: 0.08 m/s; realistic
    # 5+6, seed 2002, it fired 0.16 s after the loss and the fault estimate's own trigger 0.41 s.)
    excitation: {mode: on_change, amplitude_n: 0.2, burst_amplitude_n: 0.8, burst_s: 4.0, startup_s: 3.0,
                 drop_cusum: 20.0, drop_std_mps: 0.05, drop_slack: 2.0}
    # On a vehicle whose motors lag (the rotor-level plants: the estimator assumes a motor time
    # constant), from 1 s after the start and when the companion commands the motors: two moves
    # that predict the lag. One held move over the 1 s horizon steers the attitude only through the
    # position terms; in-process on the realistic hover one weak motor flipped 44 of 216 flights with
    # it, 12 with these two (docs/estimation.md, "One weak motor on the realistic plant"). Their
    # input-rate weight is 3x the single move's: at 0.1 the 10 ms first move, nearly free in the
    # plan, chattered (0.13 N step to step in hover against 0.034 with one move, 0.073-0.080 at 0.3),
    # and against PX4 SITL the onset isolator then named a healthy pair lost; at 1.0 a stopped
    # opposite pair was named late (0.61-0.64 s) and 2 of 3 such flights were lost. With --output
    # rates the autopilot's rate loop steers the attitude and the single move flies throughout.
    horizon_nc_lagging: 2
    r_rate_lagging: 0.3
    # While this NMPC flies the start of such a vehicle (lagging_start_s, before the two moves): a
    # 25 deg tilt bound. On the realistic plant the figure-eight's start flipped 5 of 86 healthy
    # lemniscates at 0.5-0.6 s with the 50 deg bound (the reference leaves at 1.7 m/s while the
    # estimator's start transient is under way), none of the same 86 with 25 (docs/rotor_loss.md).
    start_tilt_max_deg: 25.0
    # A second start far from the hover: beyond 1.5 rad/s of roll or pitch rate or 30 deg of tilt,
    # when the first plan's torque turns the vehicle further from level, the problem is solved
    # again from an attitude loop's thrusts and the cheaper plan flown. After a stall of the live
    # loop on the realistic plant the warm start led SLSQP to a plan that rolled the vehicle
    # further over (cost 1724) where one that turns it back exists (cost 443). Three 0.3 s stalls
    # between a step's telemetry and its setpoint (tests/harness/stall_companion.py, realistic
    # hover, seeds 1-16): 16 of 16 flights held with it, 13 of 16 without (docs/reliability.md,
    # "A stalled companion").
    multistart_rate_radps: 1.5
    multistart_tilt_deg: 30.0
  # The single held move throughout, on every vehicle (the default before the two moves above).
  one_move:
    <<: *default
    horizon_nc_lagging: 1
