# Robust tuning (mcengine optimize): the 1-DOF preview MPC's exosystem-KF settings (process
# and measurement noise, initial covariance) that minimise CVaR_0.9 of the contact-window
# placement error over uncertain plants, true sensing latency, detune and sensor noise, with
# no failed episode allowed.
#   mcengine optimize configs/optimize_robust.yaml --out results/optimize_robust
# The MPC weights (controller.q_p, q_v, r) are structural (they set the QP matrices the
# rollout is compiled with), so they cannot be variables; the KF settings can.
# 3 s episodes: free window 1-2 s, contact window moved to 2.5-3 s (after the 2-2.5 s ramp).
study: optimize_robust
plant: {dof: 1}
controllers: [preview_mpc]
duration_s: 3.0
task: {contact_window_s: [2.5, 3.0]}
backend: jax
optimize:
  variables:
    controller.kf_q_um: {bounds: [0.01, 1.0], log: true}   # default 0.1
    controller.kf_r_um: {bounds: [1.0, 25.0], log: true}   # default 5
    controller.kf_p0_um: {bounds: [5.0, 2000.0], log: true}   # default 300
  scenarios:
    seeds: {start: 0, count: 1}
    n: 32
    method: latin
    seed: 0
    parameters:
      plant.mass_ratio: [0.6, 1.4]
      plant.k_env_ratio: [0.5, 1.5]
      surface.detune: [-0.05, 0.05]
      sensor.noise_um: [1.0, 10.0]
      sensor.latency_ms: {bounds: [13.0, 17.0], step: 1.0}   # the true latency, whole 1 ms ticks
  objective:
    - {metric: rms_e_contact_um, stat: cvar, alpha: 0.9}
  constraints:
    - {metric: failed, max: 0}
  method: gradient
  iterations: 6
  learning_rate: 0.3
  fresh: {seeds: {start: 100, count: 1}, n: 32, seed: 1}
