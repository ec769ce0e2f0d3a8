# Gradient method: forward (see tsopt.sensitivity).
defaults:
  - sensitivity_schema
  - _self_

method: forward
