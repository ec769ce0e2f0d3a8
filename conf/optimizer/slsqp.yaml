# SLSQP (scipy): sequential quadratic programming, the paper's deterministic method family.
defaults:
  - slsqp_schema
  - _self_
