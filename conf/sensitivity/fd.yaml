# Gradient method: fd (see tsopt.sensitivity).
defaults:
  - sensitivity_schema
  - _self_

method: fd
