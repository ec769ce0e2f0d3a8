# Elastic pendulum benchmark, paper section 4: eqs. (33)-(43), Table 3.
defaults:
  - pendulum_schema
  - _self_

name: pendulum
model: {}
  # Every default is the model's own, stated once in tsopt/systems/pendulum/model.py (Table 3,
  # section 4.2) and read by the schema PendulumConf; `tsopt --cfg job` prints them. Keys:
  # m (kg), g (m/s^2), theta0_deg (eq. 36), r_eq (m, eq. 39), W_ini (N m, eq. 40),
  # c, d, k ({value, lower, upper}: N/m, N s/m, m/(s rad^2); Table 3), r0_branch (compressed |
  # stretched, eq. 42), W_ini_reading (literal | above_equilibrium), t_end (s, eq. 43), r_min (m).
criterion:
  state: theta      # psi = int_0^t_end theta^2 dt, eq. (43)
report:
  _target_: tsopt.systems.pendulum.report.PendulumReport   # Table 4 beside the results, Figures 7-8
