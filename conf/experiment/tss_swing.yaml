# @package _global_
# Tethered satellite system: swing. tsopt experiment=tss_swing [system.n=50]
defaults:
  - override /system: tss_swing

experiment_name: tss_swing
solver:
  backend: auto               # compiled (the tether traces), ~100x the numpy right-hand side
  method: DOP853
  rtol: 1.0e-8                 # offsets from the reference orbit are <= 1e5 m: ~1 mm resolution
  atol: 1.0e-6                 # m and m/s
analysis:
  fn: tsopt.systems.tss.studies.swing
  dt: 0.2                      # s, output step: the payload rocks at <= 0.17 Hz (period >= 6 s), >= 29 samples a period
  convergence_horizon: 400.0   # s, rerun with halved tolerances over this window
  save_every: 25               # trajectory.npz every 5 s (as with the former 1 s step)
  zoom_s: 120.0                # s, attitude zoom panel: the first overturn, else the largest tilt (0: none)
