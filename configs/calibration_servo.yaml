# Calibration, step 3c (issue 12 §5; docs/reproducing-the-paper.md, "Calibrating the gaps to the paper"): the Morris
# step's largest free-window errors all have a soft tissue servo (servo_kp = 3000 N/m) with a
# small initial KF covariance; this grid puts the tissue servo and the KF's initial sigma on
# all of Table I, every other key at its default.
#   mcengine sweep configs/calibration_servo.yaml
study: calibration_servo
plant: {dof: 1}
controllers: [lab_pd, impedance, preview_mpc]
seeds: {start: 0, count: 1}
backend: jax
chunk_size: 72
grid:
  plant.servo_kp: [3000.0, 5000.0, 8000.0, 12000.0]
  plant.servo_kv: [40.0, 78.0, 120.0]
  controller.kf_p0_um: [30.0, 300.0]
