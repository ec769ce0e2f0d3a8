# Default integrator: scipy DOP853 on the numpy path, rtol 1e-7 / atol 1e-9, at least as
# accurate as torchdiffeq dopri5 at rtol 1e-8 / atol 1e-10 (experiments/benchmarks).
defaults:
  - solver_schema
  - _self_
