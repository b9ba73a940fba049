# Local sensitivities by automatic differentiation (mcengine gradient): derivatives of the
# 1-DOF preview MPC's RMS errors at the default point, through the batched rollout (MJX +
# fixed-iteration ADMM), each beside a central finite difference of the same rollout.
#   mcengine gradient configs/gradient_demo.yaml --out results/gradient_demo
# 3 s: free window 1-2 s, contact window moved to 2.5-3 s (after the 2-2.5 s ramp) so both RMS columns exist.
study: gradient_demo
plant: {dof: 1}
controllers: [preview_mpc]
duration_s: 3.0
task: {contact_window_s: [2.5, 3.0]}
seeds: {start: 0, count: 2}
backend: jax
gradient:
  parameters: [sensor.noise_um, controller.kf_q_um, surface.detune, plant.k_env_ratio]
  outputs: [rms_e_free_um, rms_e_contact_um]
  fd_step: 1e-3          # relative central-difference step h = 1e-3 |p| (absolute 1e-3 where p = 0)
