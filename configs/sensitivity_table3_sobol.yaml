# Calibration, step 2 for Table III (issue 12 §5; docs/reproducing-the-paper.md, "Calibrating the gaps to the paper"):
# Sobol' indices of the coupled soft form's contact force, shear and lateral RMS over the four
# choices the Morris screen (configs/sensitivity_table3_morris.yaml) ranked first.
#   mcengine sweep configs/sensitivity_table3_sobol.yaml
#   mcengine sensitivity results/sensitivity_table3_sobol
# 32 x (4 + 2) = 192 full 8 s 3-DOF episodes (JAX-batched).
study: sensitivity_table3_sobol
plant: {dof: 3}
sensor: {noise_um: 5.0}
controllers: [coupled_soft]
seeds: {start: 0, count: 1}
backend: jax
chunk_size: 96
design:
  method: sobol
  n: 32
  second_order: false
  seed: 19
  noise: common
  on_fail: error
  parameters:
    controller.kf_q_lat_um: [0.2, 5.0]
    plant.friction: [0.1, 0.6]
    plant.k_env_ratio: [0.3, 1.5]
    plant.contact_damping_ratio: [0.2, 2.0]
  outputs: [peak_force_contact_mN, peak_shear_contact_mm_s, rms_lat_contact_um]
