# An opt-in profile for the 3-DOF studies, not the defaults: the unpublished 3-DOF choices
# fitted to the cells of the paper's Table III by `mcengine optimize configs/calibrate_table3.yaml`
# (CMA-ES, 6 generations of 6, seed 0, 5 um sensor noise; objective sum of log(ours / paper)^2
# over 24 cells, the four controllers x lateral / axial contact RMS, free / contact peak shear,
# peak contact force and friction: 12.64 at the defaults, 2.33 here). Which of these the
# paper's numbers pin down and which they leave free: docs/reproducing-the-paper.md,
# "Calibration to Table III".
# Not merged into paper_fit.yaml (the 1-DOF fit to Table I): the two tables need different
# contacts (Table I's forces want x0.78 of our 11.4 N/m, Table III's x0.25), so one profile
# cannot serve both; use this one with the 3-DOF configs only.
# Apply it with --profile (sweep, run, optimize, reproduce; KEY=VALUE overrides still win):
#   mcengine sweep configs/table3.yaml --profile configs/profiles/paper_fit_3dof.yaml
#   mcengine sweep configs/noise.yaml --profile configs/profiles/paper_fit_3dof.yaml
plant:
  k_env_ratio: 0.25498466742146886  # contact stiffness x the preset's (default 1: 11.4 N/m)
  friction: 0.21359988982536543     # sliding friction coefficient mu (default 0.3)
controller:
  kf_q_lat_um: 1.9652436008456435   # exosystem KF process noise per step, lateral, um (default 1)
