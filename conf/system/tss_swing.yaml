# Tethered satellite system, three-dimensional swing (paper section 3.3.2, eq. 28).
defaults:
  - tss_schema
  - _self_

name: tss
n: 20                           # particles; tsopt ... system.n=50
model:
  L_T: 20.0e3                  # m
  rho_T: 0.3e-3                # kg/m (0.3 kg/km)
  M_P: 170.0                   # kg, reentry capsule
  EA: {value: 31548.6, lower: 1.0e4, upper: 1.0e5}  # N
  D: {value: 2500.0, lower: 0.0, upper: 2.0e4}      # N s
  in_plane_deg: 30.0           # large transversal offset (the paper gives no number)
  out_of_plane_deg: 20.0
  longitudinal_m: 5.0          # small longitudinal offset
  t_end: 3200.0                # s, ~one in-plane libration period 2 pi / (sqrt(3) W)
