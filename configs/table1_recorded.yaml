# Table I (SPEC §6) on recorded surface motion instead of the harmonic surface:
# configs/traces/synthetic_nonstationary.csv, a synthetic non-stationary trace (irregular
# beat-to-beat intervals, respiratory rate and amplitude drift, baseline wander; made by
# benchmarks/make_synthetic_trace.py, seed 20261215). The controllers keep their design
# assumptions (the exosystem at f_c = 1.2 Hz, f_r = 0.25 Hz): the trace is what they were
# not designed for. The trace path is relative to this file's directory (configs/).
#   mcengine sweep configs/table1_recorded.yaml                # JAX-batched (default)
#   mcengine sweep configs/table1_recorded.yaml backend=cpu    # CPU reference (MuJoCo C + OSQP)
study: table1_recorded
plant: {dof: 1}
surface: {kind: recorded, trace: traces/synthetic_nonstationary.csv}
controllers: [lab_pd, impedance, preview_mpc]
seeds: {start: 0, count: 1}
backend: jax
