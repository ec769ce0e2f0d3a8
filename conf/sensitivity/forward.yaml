# Gradient method: forward (see tsopt.optim.gradients).
defaults:
  - sensitivity_schema
  - _self_

method: forward
