# Calibration, step 2 (issue 12 §5; docs/reproducing-the-paper.md, "Calibrating the gaps to the paper"): Sobol'
# indices of the preview MPC's Table I numbers over the five choices the Morris screen
# (configs/sensitivity_table1_morris.yaml) ranked first for it. None of them moves the
# lab-frame PD or impedance baselines except the cardiac phase.
#   mcengine sweep configs/sensitivity_table1_sobol.yaml
#   mcengine sensitivity results/sensitivity_table1_sobol
# 128 x (5 + 2) = 896 full 8 s episodes (JAX-batched).
study: sensitivity_table1_sobol
plant: {dof: 1}
controllers: [preview_mpc]
seeds: {start: 0, count: 1}
backend: jax
chunk_size: 448
design:
  method: sobol
  n: 128
  second_order: false
  seed: 17
  noise: common
  on_fail: error
  parameters:
    controller.kf_q_um: [0.02, 0.5]
    controller.kf_r_um: [1.0, 15.0]
    controller.kf_p0_um: [30.0, 1000.0]
    surface.phase_c: [0.0, 6.283185307179586]
    sensor.latency_ms: {bounds: [13, 17], step: 1}
  outputs: [rms_e_free_um, rms_e_contact_um, peak_force_contact_mN]
