# Calibration, step 3b (issue 12 §5; docs/reproducing-the-paper.md, "Calibrating the gaps to the paper"): the two
# choices the Sobol' step found first-order for the preview MPC (cardiac phase -> free
# window, true latency -> contact window) on all of Table I, every other key at its default.
#   mcengine sweep configs/calibration_phase.yaml
study: calibration_phase
plant: {dof: 1}
controllers: [lab_pd, impedance, preview_mpc]
seeds: {start: 0, count: 1}
backend: jax
chunk_size: 72
grid:
  surface.phase_c: [0.0, 1.0471975511965976, 2.0943951023931953, 3.141592653589793, 4.1887902047863905, 5.235987755982989]
  sensor.latency_ms: [14.0, 15.0, 16.0]
