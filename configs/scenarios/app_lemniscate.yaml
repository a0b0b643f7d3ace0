# The paper's lemniscate, shortened to 10 s for the live-companion tests (lockstep vs in-process).
name: app_lemniscate
duration_s: 10
seed: 0
controller: default
reference: {type: lemniscate, amplitude_m: 5.0, omega_radps: 0.3333333333333333, z0_m: 1.0, climb_mps: 0.1}
