# Calibration, step 1 (issue 12 §5; docs/reproducing-the-paper.md, "Calibrating the gaps to the paper"): which
# unpublished choices move Table I's numbers? Morris elementary effects over the KF tuning
# and start-up, the surface phases, the contact and tissue-servo model and the true latency.
#   mcengine sweep configs/sensitivity_table1_morris.yaml
#   mcengine sensitivity results/sensitivity_table1_morris
# 12 trajectories x 12 rows x 3 controllers = 432 full 8 s episodes (JAX-batched).
# The sensor pre-history (a two-valued choice, not a number) is the start-up table of docs/reproducing-the-paper.md.
study: sensitivity_table1_morris
plant: {dof: 1}
controllers: [preview_mpc, impedance, lab_pd]
seeds: {start: 0, count: 1}
backend: jax
chunk_size: 144
design:
  method: morris
  n: 12                    # trajectories
  levels: 4
  seed: 11
  noise: common
  on_fail: error
  parameters:
    controller.kf_q_um: [0.02, 0.5]       # exosystem KF process noise (default 0.1)
    controller.kf_r_um: [1.0, 15.0]       # KF design measurement sigma (default 5)
    controller.kf_p0_um: [30.0, 1000.0]   # KF initial state sigma (default 300)
    surface.phase_c: [0.0, 6.283185307179586]
    surface.phase_2c: [0.0, 6.283185307179586]
    surface.phase_r: [0.0, 6.283185307179586]
    plant.contact_damping_ratio: [0.2, 2.0]
    plant.k_env_ratio: [0.7, 1.5]         # 1.4 = the 16 N/m stiff preset's stiffness
    plant.servo_kp: [3000.0, 12000.0]
    plant.servo_kv: [40.0, 200.0]
    sensor.latency_ms: {bounds: [13, 17], step: 1}   # true latency; the controller assumes 15
  outputs: [rms_e_free_um, rms_e_contact_um, peak_force_contact_mN]
