# Tethered satellite system, deorbit back-swing (paper sections 3.1 and 3.4): a straight tether
# with a large lateral in-plane offset (ahead, as the Coriolis force leaves it after a dynamic
# release) and a small longitudinal offset, until the cut-off at ~800 s. Criterion: eq. (30).
defaults:
  - tss_schema
  - _self_

name: tss
n: 20                           # particles; tsopt ... system.n=50
model:
  L_T: 20.0e3
  rho_T: 0.3e-3
  M_P: 170.0
  EA: {value: 31548.6, lower: 1.0e4, upper: 1.0e5}
  D: {value: 2500.0, lower: 0.0, upper: 2.0e4}
  control: longitudinal        # eq. (29): F = k1 l + k2 l'; Table 2 starts from k1 = 0, k2 = 10 d_1
  k1: {value: 0.0, lower: -1.0e3, upper: 1.0e4}     # N/m   (d_1 = D (n+1) / L_T = 2.625 N s/m,
  k2: {value: 26.25, lower: 0.0, upper: 3.0e3}      # N s/m  c_1 = EA (n+1) / L_T = 33.1 N/m)
  in_plane_deg: 40.0
  longitudinal_m: 5.0
  t_end: 800.0
