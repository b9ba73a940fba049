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
# duration_s: 3 s. The QP fails in two places: early in the approach (t = 0.003-0.2 s) and at
# the end of the approach (t = 0.99-1.03 s; the approach ends at 1.0 s). 1 s episodes
# miss the second kind (CPU path: 0.505994-0.506039 fail at 1.004-1.024 s with 3 s and 8 s,
# are "ok" with 1 s, and the flip moves from 0.50599 to 0.50605). 3 s also covers the hover
# and the ramp into contact (2-2.5 s) plus 0.5 s in contact, so that a failure only contact
# could cause (the k_env_ratio axis) would show. Checked: 3 s and 8 s give the same status
# at every one of the 37 points of the CPU search and of the 148 points of the JAX search
# over latency (no failure after 1.03 s).
#
# The condition is not monotone near the edge: status alternates inside a band of about
# 0.506-0.511 (flips_seen > 1, span_lo/span_hi in the output), so k-section to tol 1e-4
# follows one flip of that band; the band, not the bisected digit, is the result.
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
