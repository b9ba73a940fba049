# Calibration, step 3 (issue 12 §5; docs/reproducing-the-paper.md, "Calibrating the gaps to the paper"): a grid over
# the choices the Morris and Sobol' steps ranked first for the preview MPC's Table I numbers,
# every other key at its default, to see which settings reach the paper's 12.0 / 1.9 um while
# the baselines stay where they are (the KF keys do not reach lab_pd or impedance; the true
# latency does reach impedance).
#   mcengine sweep configs/calibration_table1.yaml
study: calibration_table1
plant: {dof: 1}
controllers: [preview_mpc]
seeds: {start: 0, count: 1}
backend: jax
chunk_size: 120
grid:
  controller.kf_q_um: [0.05, 0.1, 0.2, 0.4]
  controller.kf_p0_um: [10.0, 30.0, 100.0, 300.0, 1000.0]
  controller.kf_r_um: [2.5, 5.0, 10.0]
  sensor.latency_ms: [15.0, 16.0]
