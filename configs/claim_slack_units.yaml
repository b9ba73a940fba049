# Paper force-table claim "the soft cap costs tracking like the hard form's at 2.0 mN" and
# realism-ablation claim "the force-sensor row narrows the gap (peak - F_max) at a cost in
# RMS" against the soft row's slack weight controller.rho_f (default 5e7, SI: per m^2 of
# slack; 5e11 per m^2 = 5e5 per mm^2, the paper's numbers if its slack is in mm). The force
# study's settings (configs/force.yaml) at F_max = 2.0 mN; force_sensor false = the realism
# study's baseline, true = its force-sensor row (configs/realism.yaml). One seed, as the paper.
# docs/reproducing-the-paper.md "What the four failing claims depend on" reads the table.
#   mcengine sweep configs/claim_slack_units.yaml
#   mcengine sweep configs/claim_slack_units.yaml 'controllers=[force_soft]' controller.rho_f=5.0e+9 controller.force_sensor=true 'grid={sensor.force_noise_mN: [0.0, 0.02]}'
study: claim_slack_units
plant: {dof: 1, contact: stiff_contact}
controller: {f_max_mN: 2.0}
controllers: [force_hard, force_soft]
grid:
  controller.rho_f: [5.0e+7, 5.0e+8, 5.0e+9, 5.0e+11]
  controller.force_sensor: [false, true]
seeds: {start: 0, count: 1}
backend: jax
