# Gradient method: fd (see tsopt.optim.gradients).
defaults:
  - sensitivity_schema
  - _self_

method: fd
