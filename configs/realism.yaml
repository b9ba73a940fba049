# Paper hardware-realism ablation (SPEC §3.6, §6): the soft force row at F_max = 2.0 mN.
# One zipped axis = one condition per column: baseline; needle geometry only (probe box
# 5 mm x 175 um x 30 um); phantom compliance only (servo 3000 N/m, 78 N s/m); force-sensor
# row only (contact force read back with N(0, sensor.force_noise_mN = 0.02 mN) noise, the
# row's bound corrected by the sensed-minus-predicted gap held over the horizon); all three.
#   mcengine sweep configs/realism.yaml
study: realism
plant: {dof: 1, contact: stiff_contact}
controller: {f_max_mN: 2.0}
controllers: [force_soft]
zip:
  plant.tip:               [capsule, probe_box, capsule, capsule, probe_box]
  plant.phantom:           [stiff, stiff, soft, stiff, soft]
  controller.force_sensor: [false, false, false, true, true]
seeds: {start: 0, count: 1}
backend: jax
