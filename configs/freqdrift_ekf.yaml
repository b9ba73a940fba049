# Beyond the paper (issue 10 part 1): the EKF on the cardiac rate (preview_ekf) against
# the zero-crossing tracker (preview_adaptive) and fixed-frequency preview, 10 seeds
# (sensor noise and thus estimates differ per seed), same scenario as freqdrift.yaml.
#   mcengine sweep configs/freqdrift_ekf.yaml
study: freqdrift_ekf
plant: {dof: 1}
surface: {drift: true, drift_to_hz: 1.6, drift_window_s: [2.0, 5.0]}
task: {hover_only: true, free_window_s: [1.0, 2.0], drift_window_s: [5.5, 8.0]}
duration_s: 8.0
controllers: [preview_fixed, preview_adaptive, preview_ekf]
grid:
  sensor.rate_hz: [25, 1000]
seeds: {start: 0, count: 10}
backend: jax
