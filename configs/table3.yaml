# Paper Table III (SPEC §6): 3-DOF at 5 um per-axis sensor noise, shear budget 0.8 mm/s.
#   mcengine sweep configs/table3.yaml
study: table3
plant: {dof: 3}
sensor: {noise_um: 5.0}
controllers: [lab_pd_3axis, axial_only, coupled_hard, coupled_soft]
seeds: {start: 0, count: 1}
backend: jax
