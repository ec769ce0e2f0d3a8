# @package _global_
# Tethered satellite system: deorbit. tsopt experiment=tss_deorbit [system.n=50]
defaults:
  - override /system: tss_deorbit

experiment_name: tss_deorbit
solver:
  backend: auto               # compiled (the tether traces), ~100x the numpy right-hand side
  method: DOP853
  rtol: 1.0e-8                 # offsets from the reference orbit are <= 1e5 m: ~1 mm resolution
  atol: 1.0e-6                 # m and m/s
analysis:
  fn: tsopt.systems.tss.studies.deorbit
  dt: 0.1                      # s, output step: the tumbling payload turns at <= 0.6 Hz (period >= 1.7 s), >= 17 samples a period
  convergence_horizon: 200.0   # s, rerun with halved tolerances over this window
  save_every: 10               # trajectory.npz every 1 s
  zoom_s: 120.0                # s, attitude zoom panel: the first overturn, else the largest tilt (0: none)
