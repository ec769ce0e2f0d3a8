# Gradient method: adjoint (see tsopt.sensitivity).
defaults:
  - sensitivity_schema
  - _self_

method: adjoint
