# Calibration, step 1 for Table III (issue 12 §5; docs/reproducing-the-paper.md, "Calibrating the gaps to the paper"):
# which unpublished choices move the 3-DOF contact force and the coupled forms' contact shear?
#   mcengine sweep configs/sensitivity_table3_morris.yaml
#   mcengine sensitivity results/sensitivity_table3_morris
# 8 trajectories x 10 rows x 2 controllers = 160 full 8 s 3-DOF episodes (JAX-batched).
study: sensitivity_table3_morris
plant: {dof: 3}
sensor: {noise_um: 5.0}
controllers: [coupled_soft, axial_only]
seeds: {start: 0, count: 1}
backend: jax
chunk_size: 80
design:
  method: morris
  n: 8
  levels: 4
  seed: 13
  noise: common
  on_fail: error
  parameters:
    controller.kf_q_lat_um: [0.2, 5.0]    # lateral exosystem KF process noise (default 1)
    controller.kf_p0_um: [30.0, 1000.0]
    surface.slip_phase: [0.0, 6.283185307179586]
    surface.phase_c: [0.0, 6.283185307179586]
    plant.contact_damping_ratio: [0.2, 2.0]
    plant.k_env_ratio: [0.3, 1.5]
    plant.friction: [0.1, 0.6]
    plant.servo_kp: [3000.0, 12000.0]
    plant.servo_kv: [40.0, 200.0]
  outputs: [peak_force_contact_mN, mean_force_contact_mN, peak_shear_contact_mm_s, rms_lat_contact_um]
