# Calibration by optimisation for Table III (docs/reproducing-the-paper.md, "Calibration to Table III"):
# the unpublished 3-DOF choices the Table III screens found influential (contact stiffness,
# friction, lateral KF process noise), fitted by CMA-ES to the cells of the paper's Table III
# (the four controllers x lateral / axial contact RMS, free / contact peak shear, peak contact
# force and friction), each cell scored as log(ours / paper)^2 over the same seed.
#   mcengine optimize configs/calibrate_table3.yaml --out /tmp/calib3
study: calibrate_table3
plant: {dof: 3}
sensor: {noise_um: 5.0}
controllers: [lab_pd_3axis, axial_only, coupled_hard, coupled_soft]
backend: jax
optimize:
  variables:
    plant.k_env_ratio: {bounds: [0.2, 1.5], log: true}       # contact stiffness x 11.4 N/m, default 1
    plant.friction: {bounds: [0.05, 0.6]}                    # sliding friction mu, default 0.3
    controller.kf_q_lat_um: {bounds: [0.3, 10.0], log: true} # lateral KF process noise, default 1
  scenarios:
    seeds: {start: 0, count: 1}
  objective:
    - targets:
        lab_pd_3axis:
          rms_lat_contact_um: 134.5
          rms_ax_contact_um: 248.7
          peak_shear_free_mm_s: 1.38
          peak_shear_contact_mm_s: 1.35
          peak_force_contact_mN: 1.77
          peak_friction_contact_mN: 0.17
        axial_only:
          rms_lat_contact_um: 134.6
          rms_ax_contact_um: 2.0
          peak_shear_free_mm_s: 1.33
          peak_shear_contact_mm_s: 1.34
          peak_force_contact_mN: 1.18
          peak_friction_contact_mN: 0.13
        coupled_hard:
          rms_lat_contact_um: 2.1
          rms_ax_contact_um: 1.9
          peak_shear_free_mm_s: 0.63
          peak_shear_contact_mm_s: 0.50
          peak_force_contact_mN: 1.45
          peak_friction_contact_mN: 0.49
        coupled_soft:
          rms_lat_contact_um: 2.1
          rms_ax_contact_um: 1.9
          peak_shear_free_mm_s: 0.62
          peak_shear_contact_mm_s: 0.50
          peak_force_contact_mN: 1.43
          peak_friction_contact_mN: 0.40
      loss: sq_log_ratio
  constraints:
    - {metric: failed, max: 0}
  method: cmaes
  generations: 6
  population: 6
  sigma0: 0.3
  seed: 0
