# Tuned mass damper with velocity feedback on the primary (tsopt.systems.tmd): a linear
# benchmark whose structural optimum is known in closed form (Warburton 1982).
defaults:
  - tmd_schema
  - _self_

name: tmd
model:
  mass_ratio: 0.05  # m2 / m1; the default bounds are designed for 0.01..0.2
  m1: 1.0           # kg, primary mass
  k1: 1.0           # N/m, primary stiffness
  # null: derived from mass_ratio (tsopt.systems.tmd.RELATIVE), with omega1 = sqrt(k1 / m1)
  k_a: {value: null, lower: null, upper: null}  # N/m: m2 omega1^2 in [0.25, 2.25] m2 omega1^2
  c_a: {value: null, lower: null, upper: null}  # N s/m: 0.25 * 2 m2 omega1 in [0, 0.4] 2 m2 omega1
  g: {value: null, lower: null, upper: null}    # N s/m: 0 in [0, 2] sqrt(k1 m1)
  t_end: 300.0      # s; the neglected tail is <= 2e-13 of psi at mass ratio 0.05
criterion:
  state: x1         # psi = int_0^t_end x1^2 dt
report:
  _target_: tsopt.systems.tmd.report.TMDReport   # the closed-form optimum beside the results
