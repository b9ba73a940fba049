# The running-QP failure boundary of the preview MPC along the true tip mass (paper §VI-E /
# App. common-P: the QP becomes infeasible below m/m_nom = 0.5051-0.5053; the linear
# stability bound of the fixed gain is 0.5161; robustness.yaml: mass -50 % ends
# qp_infeasible at 0.129 s while -40 % tracks), extended over the true sensing latency
# (the controller keeps assuming 15 ms) and the contact stiffness.
#   mcengine boundary configs/mass_boundary.yaml
# Round 0 runs both bracket ends of every grid point; each later round runs k = 7 interior
# points of every open bracket in one batched call (bracket width / 8 per round: 5 rounds
# to tol 1e-4 from a width of 0.5). One flip per bracket is assumed.
#
# duration_s: 3 s covers the approach (0-1 s, where the QP fails), the hover and the ramp
# into contact (2-2.5 s) plus 0.5 s in contact, so a failure that only contact could cause
# (the k_env_ratio axis) would show. Checked on the CPU path: 8 s and 3 s (and 1 s) give the
# same status at mass ratios around the flip (see the report in the README).
study: mass_boundary
plant: {dof: 1}
controllers: [preview_mpc]
duration_s: 3.0
boundary:
  parameter: plant.mass_ratio
  bracket: [0.3, 0.8]
  condition: status != ok
  tol: 1.0e-4
  k: 7
  max_rounds: 20
  seeds_rule: any
grid:
  sensor.latency_ms: [10, 15, 20, 25]
  plant.k_env_ratio: [0.5, 1.0, 1.5]
seeds: {start: 0, count: 1}
backend: jax
