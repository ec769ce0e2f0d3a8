# @package _global_
# Tethered satellite system: stationkeeping. tsopt experiment=tss_stationkeeping [system.n=50]
defaults:
  - override /system: tss_stationkeeping

experiment_name: tss_stationkeeping
solver:
  backend: auto               # compiled (the tether traces), ~100x the numpy right-hand side
  method: DOP853
  rtol: 1.0e-8                 # offsets from the reference orbit are <= 1e5 m: ~1 mm resolution
  atol: 1.0e-6                 # m and m/s
analysis:
  fn: tsopt.systems.tss.studies.stationkeeping
  dt: 2.0                      # s, output step (Nyquist ~ 800 W, far above the modes of Table 1); the fastest
                               # plotted motion (r_P, u_i at ~56 W, period ~99 s) gets ~50 samples a period
  convergence_horizon: 600.0   # s, rerun with halved tolerances over this window
  save_every: 5                # trajectory.npz every 10 s
