# Elastic pendulum benchmark, paper section 4: eqs. (33)-(43), Table 3.
defaults:
  - pendulum_schema
  - _self_

name: pendulum
model:
  m: 1.0            # kg
  g: 9.81           # m/s^2
  theta0_deg: 30.0  # eq. (36)
  r_eq: 1.5         # m, eq. (39)
  W_ini: 8.0        # N m, eq. (40)
  c: {value: 20.0, lower: 10.0, upper: 40.0}   # N/m, Table 3
  d: {value: 1.0, lower: 0.1, upper: 10.0}     # N s/m
  k: {value: 1.0, lower: -4.0, upper: 4.0}     # m/(s rad^2), eq. (34)
  r0_branch: compressed  # root of the energy condition (42): compressed | stretched
  W_ini_reading: literal  # literal: gravity from r_eq + spring stretch from l0 (sec. 4.2) | above_equilibrium
  t_end: 100.0      # s, eq. (43)
  r_min: 0.01       # m; shorter is a failed (collapsed) design
criterion:
  state: theta      # psi = int_0^t_end theta^2 dt, eq. (43)
report:
  _target_: tsopt.systems.pendulum.report.PendulumReport   # Table 4 beside the results, Figures 7-8
