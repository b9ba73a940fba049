# Paper §VIII-D model-mismatch list (SPEC §6): the proposed controller with the plant
# perturbed while the controller keeps its nominal assumptions (m = 1 g, f_c = 1.2 Hz,
# tau = 15 ms). One zipped axis = one case per column:
#   nominal, mass +50 %, -40 %, -50 %, detune +8 %, latency 20 ms, stiffness +50 %,
#   40 um broadband + ectopic beat, all combined.
# The -50 % case is outside the certified mass box: it must end with status qp_infeasible.
#   mcengine sweep configs/robustness.yaml
study: robustness
plant: {dof: 1}
controllers: [preview_mpc]
zip:
  plant.mass_ratio:      [1.0, 1.5, 0.6, 0.5, 1.0,  1.0,  1.0, 1.0,   1.5]
  surface.detune:        [0.0, 0.0, 0.0, 0.0, 0.08, 0.0,  0.0, 0.0,   0.08]
  sensor.latency_ms:     [15,  15,  15,  15,  15,   20,   15,  15,    20]
  plant.k_env_ratio:     [1.0, 1.0, 1.0, 1.0, 1.0,  1.0,  1.5, 1.0,   1.5]
  surface.broadband_um:  [0.0, 0.0, 0.0, 0.0, 0.0,  0.0,  0.0, 40.0,  40.0]
  surface.ectopic:       [false, false, false, false, false, false, false, true, true]
seeds: {start: 0, count: 1}
backend: jax
