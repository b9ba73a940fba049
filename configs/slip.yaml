# Paper Table IV-b (SPEC §6): lateral slip amplitude sweep; x and y vary together.
#   mcengine sweep configs/slip.yaml
study: slip
plant: {dof: 3}
controllers: [axial_only, coupled_hard]
zip:
  surface.slip_x_um: [50.0, 100.0, 150.0, 225.0, 300.0]
  surface.slip_y_um: [33.0, 67.0, 100.0, 150.0, 200.0]
seeds: {start: 0, count: 1}
backend: jax
