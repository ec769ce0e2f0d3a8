# scipy.optimize.differential_evolution, vectorized: each generation is one batched solve.
defaults:
  - de_schema
  - _self_
