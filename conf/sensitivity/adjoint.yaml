# Gradient method: adjoint (see tsopt.optim.gradients).
defaults:
  - sensitivity_schema
  - _self_

method: adjoint
