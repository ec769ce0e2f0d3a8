# Gradient method: backprop (see tsopt.sensitivity).
defaults:
  - sensitivity_schema
  - _self_

method: backprop
