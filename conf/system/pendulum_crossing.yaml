# The elastic pendulum of section 4 with a final condition, eq. (3): psi = int_0^t_4 theta^2 dt up
# to the 4th zero crossing of theta (two full swings), instead of over a fixed t_end, e.g.
#   tsopt system=pendulum_crossing optimizer=lbfgsb
# The gradient includes how t_4 moves with the design (tsopt/integrate/events.py).
defaults:
  - pendulum_schema
  - _self_

name: pendulum_crossing
model:
  t_end: 20.0       # s: the horizon of the event search; in Table 3's box t_4 is 3.8-5.9 s
criterion:
  state: theta
final_condition:
  _target_: tsopt.ZeroCrossing
  state: theta
  count: 4          # the 4th root of H = theta
  direction: both   # both | rising | falling
  if_missing: fail  # fewer than 4 crossings before t_end: a failed design (horizon: psi at t_end)
