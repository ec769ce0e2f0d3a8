# Tethered satellite system, stationkeeping (paper section 3.3.1, eq. 26; Modi et al.'s parameters).
# Starts from the solved quasi-static equilibrium plus a longitudinal vibration, no transversal offset.
defaults:
  - tss_schema
  - _self_

name: tss
n: 20                           # particles; tsopt ... system.n=50
model:
  L_T: 100.0e3                 # m
  rho_T: 5.76e-3               # kg/m (5.76 kg/km)
  M_P: 500.0                   # kg
  I_P: [47.0, 38.0, 38.0]      # kg m^2: the 170 kg capsule's inertia scaled by mass (same geometry)
  EA: {value: 2.8e5, lower: 1.0e4, upper: 1.0e6}   # N
  D: {value: 2500.0, lower: 0.0, upper: 2.0e4}     # N s (Sabath)
  longitudinal_m: 50.0         # m payload displacement along the tether (static stretch ~95 m)
  t_end: 11108.0               # s, two orbits
