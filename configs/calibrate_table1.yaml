# Calibration by optimisation (docs/reproducing-the-paper.md, "Calibration by optimisation"):
# the unpublished 1-DOF choices the calibration screens found influential, fitted by CMA-ES to
# the cells of the paper's Table I (lab_pd, impedance, preview_mpc x free / contact RMS and
# peak contact force), each cell scored as log(ours / paper)^2 over the same seed.
#   mcengine optimize configs/calibrate_table1.yaml --out /tmp/calibrate_table1
#   mcengine optimize configs/calibrate_table1.yaml sensor.latency_ms=16.0 --out /tmp/calibrate_table1_16ms
# The true sensing latency is a whole number of ticks (not a variable): the second command
# fits the same variables with a one-tick mismatch (the controller assumes 15 ms).
study: calibrate_table1
plant: {dof: 1}
controllers: [lab_pd, impedance, preview_mpc]
backend: jax
optimize:
  variables:
    controller.kf_q_um: {bounds: [0.02, 2.0], log: true}     # KF process noise, default 0.1
    controller.kf_p0_um: {bounds: [5.0, 2000.0], log: true}  # KF initial sigma, default 300
    surface.phase_c: {bounds: [-3.14159, 3.14159]}           # cardiac phase psi1, default 0
    surface.phase_r: {bounds: [-3.14159, 3.14159]}           # respiration phase psi3, default 0
    plant.k_env_ratio: {bounds: [0.6, 2.0], log: true}       # contact stiffness x 11.4 N/m
  scenarios:
    seeds: {start: 0, count: 1}
  objective:
    - targets:
        lab_pd: {rms_e_free_um: 286.1, rms_e_contact_um: 275.5, peak_force_contact_mN: 3.26}
        impedance: {rms_e_free_um: 18.3, rms_e_contact_um: 176.8, peak_force_contact_mN: 2.00}
        preview_mpc: {rms_e_free_um: 12.0, rms_e_contact_um: 1.9, peak_force_contact_mN: 3.43}
      loss: sq_log_ratio
  constraints:
    - {metric: failed, max: 0}
  method: cmaes
  generations: 14
  population: 8
  sigma0: 0.3
  seed: 0
