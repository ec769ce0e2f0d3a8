# scipy.optimize.dual_annealing: generalized simulated annealing (the paper's ASA family).
defaults:
  - dual_annealing_schema
  - _self_
