# Paper Table force (SPEC §3.6, §6; Appendix "Complete Contact-Force Trade-off"): the
# quasi-static force row p_{k+i} >= s_hat_{k+i} - F_max/K_env on the 1-DOF preview MPC,
# hard (hold-and-decay fallback on an unusable solve) and soft (per-step slack, rho_f).
# Contact: stiff_contact (16 N/m), the K_env ~ 16 N/m the paper states for this study
# (steady force ~4.8 mN at the 300 um depth); the controller's row uses the preset's
# nominal K_env, so plant and row agree quasi-statically. inf = no cap.
#   mcengine sweep configs/force.yaml
#   mcengine sweep configs/force.yaml backend=cpu
study: force
plant: {dof: 1, contact: stiff_contact}
controllers: [force_hard, force_soft]
grid:
  controller.f_max_mN: [.inf, 5.0, 4.5, 4.0, 3.0, 2.5, 2.0, 1.5]
seeds: {start: 0, count: 1}
backend: jax
