# Calibration, step 3 for Table III (issue 12 §5; docs/reproducing-the-paper.md, "Calibrating the gaps to the paper"):
# the contact stiffness, the lateral KF process noise and the friction (the Morris/Sobol'
# leaders for the 3-DOF force and shear) on all four Table III controllers.
#   mcengine sweep configs/calibration_table3.yaml
study: calibration_table3
plant: {dof: 3}
sensor: {noise_um: 5.0}
controllers: [lab_pd_3axis, axial_only, coupled_hard, coupled_soft]
seeds: {start: 0, count: 1}
backend: jax
chunk_size: 48
grid:
  plant.k_env_ratio: [0.4, 1.0]
  controller.kf_q_lat_um: [1.0, 3.0, 5.0]
  plant.friction: [0.15, 0.3]
