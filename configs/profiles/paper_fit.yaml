# An opt-in profile, not the defaults: the unpublished 1-DOF choices fitted to the cells of the
# paper's Table I by `mcengine optimize configs/calibrate_table1.yaml` (CMA-ES, 14 generations
# of 8, seed 0, 8 s episodes, true latency 15 ms = assumed; objective sum of log(ours / paper)^2
# over 9 cells: 0.735 at the defaults, 0.147 here). Which of these the paper's numbers pin
# down and which they leave free: docs/reproducing-the-paper.md, "Calibration by optimisation".
# Apply it with --profile (sweep, run, optimize, reproduce; KEY=VALUE overrides still win):
#   mcengine sweep configs/table1.yaml --profile configs/profiles/paper_fit.yaml
# or in Python: mcengine.config.load.load_config(path, profiles=["configs/profiles/paper_fit.yaml"])
controller:
  kf_q_um: 0.8367780530947517     # exosystem KF process noise per step, um (default 0.1)
  kf_p0_um: 10.012738013885237    # KF initial sigma, um (default 300)
surface:
  phase_c: 1.9807224744009604     # cardiac phase psi1, rad (default 0)
  phase_r: -1.1830067173045786    # respiration phase psi3, rad (default 0)
plant:
  k_env_ratio: 0.7817348877233137 # contact stiffness x the preset's (default 1: 11.4 N/m)
