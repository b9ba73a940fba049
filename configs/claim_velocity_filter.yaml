# Paper Table IV claim "fixed-rate preview's drift-window velocity exceeds feedback's at
# 25 Hz sensing" against the impedance baseline's unpublished velocity filter
# (controller.vel_filter_hz, default 10 Hz): the freqdrift scenario (configs/freqdrift.yaml)
# at 25 Hz sensing with the filter's cutoff swept. One seed, as the paper.
# docs/reproducing-the-paper.md "What the four failing claims depend on" reads the table
# (the filter hardly moves the baseline's peak; its stiffness does, the second command).
#   mcengine sweep configs/claim_velocity_filter.yaml
#   mcengine sweep configs/claim_velocity_filter.yaml 'controllers=[impedance]' 'grid={controller.k_m: [2.5, 5, 10, 20]}'
study: claim_velocity_filter
plant: {dof: 1}
surface: {drift: true, drift_to_hz: 1.6, drift_window_s: [2.0, 5.0]}
sensor: {rate_hz: 25}
task: {hover_only: true, free_window_s: [1.0, 2.0], drift_window_s: [5.5, 8.0]}
duration_s: 8.0
controllers: [impedance, preview_fixed]
grid:
  controller.vel_filter_hz: [2.5, 5, 10, 25, 50, 100]
seeds: {start: 0, count: 1}
backend: jax
