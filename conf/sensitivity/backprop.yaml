# Gradient method: backprop (see tsopt.optim.gradients).
defaults:
  - sensitivity_schema
  - _self_

method: backprop
