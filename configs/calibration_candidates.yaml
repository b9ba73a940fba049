# Calibration, step 4 (issue 12 §5; docs/reproducing-the-paper.md, "Calibrating the gaps to the paper"): Table I at
# the candidate settings the screen and the scans point to, beside the defaults. Rows (zip):
#   1 defaults                      2 tissue servo 3000 N/m, 120 N s/m
#   3 servo 3000 / 78 (soft phantom) 4 true latency 16 ms (the controller assumes 15)
#   5 a start-up combination from the Morris design (KF q 0.5 um, P0 30 um, respiration
#     phase 4pi/3) with the 16 ms latency     6 the same start-up at 15 ms
#   mcengine sweep configs/calibration_candidates.yaml
study: calibration_candidates
plant: {dof: 1}
controllers: [lab_pd, impedance, preview_mpc]
seeds: {start: 0, count: 1}
backend: jax
zip:
  plant.servo_kp:      [8000.0, 3000.0, 3000.0, 8000.0, 8000.0, 8000.0]
  plant.servo_kv:      [120.0, 120.0, 78.0, 120.0, 120.0, 120.0]
  sensor.latency_ms:   [15.0, 15.0, 15.0, 16.0, 16.0, 15.0]
  controller.kf_q_um:  [0.1, 0.1, 0.1, 0.1, 0.5, 0.5]
  controller.kf_p0_um: [300.0, 300.0, 300.0, 300.0, 30.0, 30.0]
  surface.phase_r:     [0.0, 0.0, 0.0, 0.0, 4.1887902047863905, 4.1887902047863905]
