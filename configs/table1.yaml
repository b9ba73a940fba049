# Paper Table I (SPEC §6): 1-DOF, three controllers, nominal plant.
# Every key not given here takes its default from mcengine/params.py.
#   mcengine sweep configs/table1.yaml                # JAX-batched (default)
#   mcengine sweep configs/table1.yaml backend=cpu    # CPU reference (MuJoCo C + OSQP)
study: table1
plant: {dof: 1}
controllers: [lab_pd, impedance, preview_mpc]
seeds: {start: 0, count: 1}
backend: jax
