# Paper noise-shear-feasibility curve (SPEC §6): 3 formulations x 5 noise levels x 10 seeds.
#   mcengine sweep configs/noise.yaml
study: noise
plant: {dof: 3}
controllers: [no_row, coupled_hard, coupled_soft]
grid:
  sensor.noise_um: [5.0, 7.5, 10.0, 12.5, 15.0]
seeds: {start: 0, count: 10}
backend: jax
