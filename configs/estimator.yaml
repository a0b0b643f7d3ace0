# State / actuator-fault estimator (companion.core.estimation.EstimatorConfig).
# Units: state X = [phi phid theta thetad psi psid x xd y yd z zd] in rad, rad/s, m, m/s;
# measurements y = [phi phid theta thetad psi psid x y z]. Variances are per filter step (dt 0.01 s).
kind: aekf            # truth | ekf | aekf  (truth: the pipeline passes the plant state, no filter)

# Process noise Q (per step). The model is the plant's own equations, so Q covers forward-Euler
# vs RK4 discretisation, motor lag if configured, and above all the fault change the adaptive law
# has not absorbed yet: a 0.1 step fault on one motor is a 0.25 N error, i.e. ~2e-3 rad/s per step
# on a rate and ~2e-4 m/s on a velocity. Angles and positions are integrals of those: 1e-8.
# Measured (docs/estimation.md): 1e-5 on rates and velocities settles theta faster than 1e-6 or
# 1e-7 (a smaller Q makes the filter explain the fault with the state, e.g. a drifting zd).
q_diag: [1.0e-8, 1.0e-5, 1.0e-8, 1.0e-5, 1.0e-8, 1.0e-5,
         1.0e-8, 1.0e-5, 1.0e-8, 1.0e-5, 1.0e-8, 1.0e-5]

# Measurement noise R: "small sensor noise" of a good attitude/position solution:
# angles 3 mrad std, rates 10 mrad/s, positions 1 cm. The anomaly detector raises a channel to
# 1e4 for a step (per-step override), which makes the update ignore it.
r_diag: [1.0e-5, 1.0e-4, 1.0e-5, 1.0e-4, 1.0e-5, 1.0e-4, 1.0e-4, 1.0e-4, 1.0e-4]

# The measured vertical velocity as a tenth measurement row (LOCAL_POSITION_NED's vz live; the
# rotor-level plants' velocity sensor in-process), with variance r_vz per step: (5 cm/s)^2, an
# RTK-class velocity (the realistic plant's sensor; configs/plants/realistic.yaml). Off here: the
# paper's nine rows have none, and its plant measures none. companion.assemble.offset_free turns it
# on for every rotor-level plant preset: the position alone, 3 cm of noise, shows a sudden uniform
# loss late, and the vehicle fell 1.35-1.55 m at 0.5 on the realistic plant (0.92-1.05 m with it;
# Fig. 3 there tolerates 0.60 against 0.58: docs/estimation.md).
fuse_vz: false
r_vz: 2.5e-3

# Initial state covariance: measured states start within a few R of the truth; velocities
# (not measured) may be off by ~0.3 m/s at start-up.
p0_diag: [1.0e-4, 1.0e-3, 1.0e-4, 1.0e-3, 1.0e-4, 1.0e-3,
          1.0e-3, 1.0e-1, 1.0e-3, 1.0e-1, 1.0e-3, 1.0e-1]

# Zhang's S (theta "covariance" of the adaptive law): S0 = s0 I. Public scripts use 0.1 .. 0.65.
# Ours is 0.03 = s_max (below): under excitation S settles far below either value, so convergence
# is unchanged (measured: identical times for s_max 0.03 / 0.1 / 0.3), while in unexcited
# directions a smaller S means a smaller gain, i.e. less noise-driven wandering.
s0: 0.03
theta0: 0.0           # start healthy
# lambda: the paper's Table I has 0.98 (memory ~ 1 / (1 - lambda) = 50 steps = 0.5 s). Ours is
# 0.995 (2 s): with the onset isolator below taking the first tenths of a second after a fault,
# the adaptive law refines rather than finds, and a longer memory halves the noise on the
# estimate (eq. 15 flights, 5 trials: settled error 0.012 against 0.020 with 0.98, worst-trial
# convergence 0.58 s against "never" for one motor, because a noise excursion crossed 0.02).
forgetting: 0.995

# Covariance resetting (reset_on_change): when one of the excitation's triggers starts a burst
# while none is running, outside the start-up (configs/controller.yaml: the fault estimate moving
# by trigger_theta within trigger_window_s, or the vertical-drop CUSUM), the pipeline restarts S at
# s0: all of it where the estimate moved (the disturbance's block too: a uniform loss and a
# vertical force look the same in hover, and the split the old S made between them would be kept),
# the motor block only at a drop (a stopped rotor's thrust must not go to a restarted disturbance).
# Off here: the paper's plant has the onset isolator for that.
reset_on_change: false

# On a vehicle that is not the estimator's model (the rotor-level plants, a real vehicle:
# companion.assemble.offset_free, which also turns on the disturbance below) a longer memory,
# 0.998 (5 s), with covariance resetting. The onset isolator looks for stopped rotors only there,
# so a partial fault change is found by the adaptive law alone, and with one memory the law
# trades its noise against its speed: Fig. 4 (eq. 15) on the realistic plant, 5 trials, with 0.995
# settled within 0.020 / 0.023 / 0.023 but half of the motors and changes took 3.1-22 s to stay
# within 0.03 (noise excursions of the weakly excited directions, and the 0.10 drops 5.4-5.6 s);
# 0.998 alone settled within 0.014 / 0.019 / 0.020 and took up to 20 s. 0.998 with the reset:
# 0.015 / 0.016 / 0.014, and every trial within 0.03 for good after at most 1.31 s. 0.995 with the
# reset retriggered itself (its noise moved the estimate by the trigger's 0.02 in 0.5 s, each
# trigger a new reset): estimates swung to 0.69. The vertical drop resets too: a large uniform
# loss starts the burst by the drop before the estimate moves, and without that reset the
# realistic Fig. 3 lost 2 of 5 at 0.57 (docs/estimation.md, "Covariance resetting").
offset_free: {forgetting: 0.998, reset_on_change: true}

# Anti wind-up: S's eigenvalues are kept in [s_min, s_max]. Without a cap, S grows by 1/lambda per
# step in every unexcited direction (saturated motor, allocation null space): x7 per second,
# measured 2.4e3 after 5 s and 5.9e7 after 10 s of hover. Measured (benchmarks/aekf.py
# --convergence, hover only, no excitation): worst final theta error 0.20 with s_max 0.03 against
# 0.93 with 0.1 or 0.3 (the estimate wanders along the unidentifiable directions to the box).
s_max: 0.03
s_min: 1.0e-9

# Theta: internal estimate projected onto this box; the value handed out is clipped to `clip`.
theta_internal: [-0.5, 1.5]
clip: [0.0, 1.0]

p_max_trace: 1.0e8    # trace(P) beyond this = diverged (status DIVERGED, reset needed)
wrap_yaw: true        # psi innovation taken modulo 2 pi

# Single-motor isolation at fault onset (companion/core/isolation.py): a bank of one-motor
# hypotheses on the roll/pitch torque the model does not explain restarts the adaptive law from
# the motor it names. Window 8 steps (80 ms), 0.03 N m of unexplained torque, at least a 0.05
# loss, at most 35 % of the torque left unexplained by the best motor (a true one-motor loss leaves
# 0-10 %; a direction between two rotors, 30 deg off each, leaves 50 %: several motors, not
# isolated), 0.5 s hold-off after an isolation, 1 s after a restart.
# A window whose rates bend by more than 10 sigma of a second difference between samples holds a
# spike, not a fault.
# The opposite-pair test (rotor-level plants) looks at 16 steps: over 8, a stopped pair 5+6 on the
# realistic plant was never named by it (the adaptive law named it after 0.81-0.86 s, docs/rotor_loss.md).
isolation: {enabled: true, window_steps: 8, threshold_nm: 0.03, min_delta: 0.05, max_misfit: 0.35,
            holdoff_s: 0.5, warmup_s: 1.0, spike_sigmas: 10.0, pair_window_steps: 16}

# Offset-free flight (docs/estimation.md): an external acceleration [m/s^2, world, z up] estimated
# with the faults and used by the NMPC's prediction. Off here (the paper's plant is its own
# model); companion.assemble.offset_free turns it on for every rotor-level plant preset.
# random_walk: the disturbance's own process noise (its block of S grows by rw^2 dt per step), so
# it follows the drag along a manoeuvre and the slow part of the turbulence instead of only the
# forgetting's 2 s memory.
# yaw_torque_*: a yaw torque [N m] estimated beside the force (0.05 N m per unit of S, a prior of
# 0.009 N m; scale 0: off). Rotor drag at unequal rotor speeds leaves a yaw moment of
# 0.003-0.005 N m along the realistic figure-eight, which without it is read as a loss on the rotors
# of one spin direction: Fig. 4 on the realistic plant settles within 0.020 / 0.023 / 0.023 with it,
# 0.031 / 0.021 / 0.037 without (docs/estimation.md). Bounded to 0.01 N m, twice the drag's: with
# 0.1 N m it also took part of a weak motor's yaw signature, and one weak motor flipped 4 of 240
# realistic hovers against 1 without it (2 with the bound).
disturbance: {enabled: false, scale_mps2: 10.0, max_mps2: 5.0, fault_warmup_s: 0.0,
              output_time_constant_s: 0.2, random_walk_mps2_per_sqrt_s: 0.3,
              yaw_torque_scale_nm: 0.05, yaw_torque_max_nm: 0.01, yaw_torque_random_walk_nm_per_sqrt_s: 0.0}
