# Demo of a sampling design (docs/usage/sensitivity.md): Sobol' indices of the 1-DOF
# preview MPC's tracking error over four plant / scenario uncertainties.
#   mcengine sweep configs/sensitivity_demo.yaml         # 64 x (4 + 2) = 384 episodes, JAX-batched
#   mcengine sensitivity results/sensitivity_demo        # indices -> results/sensitivity_demo/_sensitivity/
# Short episodes (4 s: hover window 1-2 s, contact window 3-4 s) so it runs on a 2-core CPU.
study: sensitivity_demo
plant: {dof: 1}
controllers: [preview_mpc]
duration_s: 4.0
task: {contact_window_s: [3.0, 4.0]}
seeds: {start: 0, count: 1}
backend: jax
chunk_size: 128
design:
  method: sobol
  n: 64                    # base samples (power of two); 64 x (D + 2) rows
  second_order: false
  seed: 7                  # Sobol' scramble seed: the design is reproducible bit for bit
  noise: common            # every row runs the same seed(s): paired, noise is not a factor
  on_fail: worst           # a failed episode counts as the worst ok value of that output
  parameters:
    plant.mass_ratio: [0.7, 1.4]                      # inside the certified box [0.6, 1.5]
    plant.k_env_ratio: [0.5, 2.0]
    sensor.latency_ms: {bounds: [10, 25], step: 1}    # true latency, whole 1 ms ticks
    surface.detune: [-0.10, 0.10]
  outputs: [rms_e_free_um, rms_e_contact_um, peak_force_contact_mN]
