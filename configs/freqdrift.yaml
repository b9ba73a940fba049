# Paper Table IV (SPEC §6, §3.5): cardiac-rate drift 1.2 -> 1.6 Hz over [2, 5] s in
# free-space hover; pre-drift window [1, 2) s, drifted window [5.5, 8) s; surface
# sensing 25 Hz (sparse) and 1 kHz (dense), sample-and-hold. One seed, as the paper.
#   mcengine sweep configs/freqdrift.yaml             # JAX-batched (default)
#   mcengine sweep configs/freqdrift.yaml backend=cpu # CPU reference
#   mcengine run configs/freqdrift.yaml               # traces of every rate + figure
# preview_ekf (not in the paper) is the EKF-on-the-rate estimator; see freqdrift_ekf.yaml.
study: freqdrift
plant: {dof: 1}
surface: {drift: true, drift_to_hz: 1.6, drift_window_s: [2.0, 5.0]}
task: {hover_only: true, free_window_s: [1.0, 2.0], drift_window_s: [5.5, 8.0]}
duration_s: 8.0
controllers: [impedance, preview_fixed, preview_adaptive, preview_ekf]
grid:
  sensor.rate_hz: [25, 1000]
seeds: {start: 0, count: 1}
backend: jax
