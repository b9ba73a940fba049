# Paper Table IV claim "adaptive preview pays a pre-drift cost at 25 Hz sensing" (paper
# pre-drift RMS 37.6 vs fixed 24.0 um) against the start of the adaptive preview's rate
# tracker, controller.tracker_f0_hz (default null = the assumed surface.f_c_hz, 1.2 Hz, the
# true rate before the drift). The paper does not publish its tracker's start; the tracker
# first measures a period at ~1.7 s, so in the pre-drift window [1, 2) s its estimate is
# its start. The freqdrift scenario (configs/freqdrift.yaml) at both sensing rates; one
# seed, as the paper. docs/reproducing-the-paper.md "What the four failing claims depend
# on" reads the table.
#   mcengine sweep configs/claim_predrift_cost.yaml
study: claim_predrift_cost
plant: {dof: 1}
surface: {drift: true, drift_to_hz: 1.6, drift_window_s: [2.0, 5.0]}
task: {hover_only: true, free_window_s: [1.0, 2.0], drift_window_s: [5.5, 8.0]}
duration_s: 8.0
controllers: [preview_fixed, preview_adaptive]
grid:
  sensor.rate_hz: [25, 1000]
  controller.tracker_f0_hz: [1.0, 1.1, 1.15, 1.2, 1.25, 1.3, 1.4]
seeds: {start: 0, count: 1}
backend: jax
