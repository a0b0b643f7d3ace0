# A real vehicle in real air: the hexa_x vehicle file (30 ms motor lag, body and rotor drag,
# +10 % mass, -10 % Jzz, -5 % thrust and torque coefficients, none of it known to the controller),
# a 3 m/s mean wind with Dryden turbulence and sensors with bias and a 10 ms delay.
name: realistic
vehicle: hexa_x.yaml
fault_kind: thrust_coefficient
substeps: 4
ground_friction: 0.5
battery: false      # the vehicle file's battery sag is opt-in (battery: true in a preset)
wind:
  mean_ned_mps: [0.0, 3.0, 0.0]     # 3 m/s from the west
  turbulence:
    # MIL-F-8785C low-altitude Dryden with W20 = the mean wind (3 m/s), evaluated at 10 ft, the
    # form's lowest altitude: sigma_u = sigma_v = 0.59 m/s, sigma_w = 0.30 m/s (20 % turbulence
    # intensity: moderate for the surface layer). The spec's "moderate" W20 = 30 kt (15 m/s) is a
    # wind no 1.5 kg hexacopter flies in.
    model: dryden_mil_f_8785c
    w20_mps: 3.0
    altitude_m: 3.048
sensors:
  # Noise: PX4 EKF2 defaults (EKF2_GYR_NOISE 0.015 rad/s, EKF2_ACC_NOISE 0.35 m/s^2); RTK-class
  # position (2 cm) and velocity (5 cm/s); attitude as an estimator outputs it (0.2-0.3 deg).
  # Bias: 0.3 deg level misalignment, 1.1 deg heading (magnetometer), residual gyro and accel
  # biases after calibration, 2-3 cm RTK base offset. Delay: 10 ms on every channel.
  attitude: {noise_std: [0.0035, 0.0035, 0.005], bias: [0.005, -0.005, 0.02], delay_s: 0.01}
  gyro:     {noise_std: [0.015, 0.015, 0.015], bias: [0.002, -0.002, 0.001], delay_s: 0.01}
  accel:    {noise_std: [0.35, 0.35, 0.35], bias: [0.05, -0.05, 0.1], delay_s: 0.01}
  position: {noise_std: [0.02, 0.02, 0.03], bias: [0.02, -0.01, 0.03], delay_s: 0.01}
  velocity: {noise_std: [0.05, 0.05, 0.05], bias: [0.0, 0.0, 0.0], delay_s: 0.01}
