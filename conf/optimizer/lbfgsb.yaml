# L-BFGS-B (scipy) with exact gradients from the sensitivity group, on the unit box.
defaults:
  - lbfgsb_schema
  - _self_
